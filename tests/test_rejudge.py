"""Re-judging a dataset with the current default test keeps the grasps that hold and drops the rest."""
import json
import shutil
from pathlib import Path

import numpy as np

from dataset_tools.rejudge import rejudge
from mg_env.datasets import load_dataset, read_rows, write_parquet

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def test_rejudge_drops_a_spoiled_grasp_and_keeps_the_rest(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(FIXTURE, src)
    shard = src / "shards" / "cube_6cm__panda.parquet"
    rows = read_rows(shard)
    assert len(rows) >= 2
    spoiled = np.asarray(rows[0]["grasp"])
    spoiled[0] += 0.3  # 30 cm away: nothing to hold
    rows[0]["grasp"] = spoiled.tolist()
    write_parquet(shard, rows)

    summary = rejudge(src, tmp_path / "dst", objects=["cube_6cm"], progress=False, robust_k=0, cross_check=None)
    panda = summary["panda"]
    assert panda["before"] == len(rows) and panda["after"] == len(rows) - 1
    assert panda["failures"] == {"no hand link touches the object after closing": 1}
    assert summary["allegro"]["survival"] == 1.0  # the fixture was judged by this very test

    ds = load_dataset(tmp_path / "dst")
    assert {g.object_id for g in ds.grasps} == {"cube_6cm"}
    kept = [g for g in ds.grasps if g.hand == "panda"]
    assert len(kept) == len(rows) - 1 and not any(np.allclose(g.vector, spoiled) for g in kept)
    card = json.loads((tmp_path / "dst" / "rejudge.json").read_text())
    assert card["per_hand"]["panda"]["after"] == len(rows) - 1


def test_rejudge_with_a_margin_and_a_second_engine(tmp_path):
    """--robust K keeps a grasp only if every perturbed trial holds it too; --cross-check counts
    how often MuJoCo's single trial agrees, and the kept rows carry its verdict."""
    src = tmp_path / "src"
    shutil.copytree(FIXTURE, src)
    shard = src / "shards" / "cube_6cm__panda.parquet"
    rows = read_rows(shard)
    far = np.asarray(rows[0]["grasp"])
    far[0] += 0.3  # 30 cm away: both engines must reject it
    rows[0]["grasp"] = far.tolist()
    write_parquet(shard, rows)

    summary = rejudge(src, tmp_path / "dst", objects=["cube_6cm"], hands=["panda"], progress=False,
                      robust_k=2, cross_check="mujoco")
    panda = summary["panda"]
    assert panda["before"] == len(rows) and panda["after"] <= len(rows) - 1
    e = panda["engines"]
    assert e["tested"] == len(rows) and e["physx_held"] <= len(rows) - 1
    assert e["agree"] >= 1  # the far grasp: both reject it
    assert 0.0 <= e["agreement"] <= 1.0 and e["both_held"] <= e["physx_held"]
    kept = read_rows(tmp_path / "dst" / "shards" / "cube_6cm__panda.parquet")
    assert len(kept) == panda["after"]
    for r in kept:
        assert r["robustness"] == 1.0 and r["cross_check"] == "mujoco"
        assert isinstance(r["cross_check_success"], bool)
    card = (tmp_path / "dst" / "README.md").read_text()
    assert "## Re-judged from src" in card and "all 2 perturbed trials" in card and "PhysX = MuJoCo" in card
    load_dataset(tmp_path / "dst")  # the manifest's checksum of the rewritten card still holds
    n_not_robust = sum(n for why, n in panda["failures"].items() if why.startswith("not robust"))
    assert panda["after"] + n_not_robust + sum(n for why, n in panda["failures"].items()
                                                if not why.startswith("not robust")) == len(rows)


def test_merge_takes_each_finished_object_once(tmp_path):
    from dataset_tools.merge import merge

    half = tmp_path / "half"
    shutil.copytree(FIXTURE, half)
    (half / "shards" / "mug_000__panda.json").unlink()  # mug_000 unfinished in this source
    merge([half, FIXTURE], tmp_path / "dst")
    ds, ref = load_dataset(tmp_path / "dst"), load_dataset(FIXTURE)
    assert sorted(g.grasp_id for g in ds.grasps) == sorted(g.grasp_id for g in ref.grasps)
    sources = json.loads((tmp_path / "dst" / "build.json").read_text())["object_sources"]
    assert sources == {"cube_6cm": str(half), "mug_000": str(FIXTURE)}


def test_merge_puts_an_object_together_from_sources_built_hand_by_hand(tmp_path):
    from dataset_tools.merge import merge

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(FIXTURE, a)
    shutil.copytree(FIXTURE, b)
    (a / "shards" / "mug_000__panda.json").unlink()  # a: mug_000 without Panda; b: mug_000 with Panda only
    for hand in ("allegro", "shadow"):
        (b / "shards" / f"mug_000__{hand}.json").unlink()
    (b / "shards" / "cube_6cm__panda.json").unlink()
    merge([a, b], tmp_path / "dst")
    ds, ref = load_dataset(tmp_path / "dst"), load_dataset(FIXTURE)
    assert sorted(g.grasp_id for g in ds.grasps) == sorted(g.grasp_id for g in ref.grasps)
    sources = json.loads((tmp_path / "dst" / "build.json").read_text())["object_sources"]
    assert sources == {"cube_6cm": str(a), "mug_000": {"allegro": str(a), "shadow": str(a), "panda": str(b)}}
    (a / "shards" / "cube_6cm__shadow.json").unlink()  # now Shadow's cube_6cm is in neither: left out
    (b / "shards" / "cube_6cm__shadow.json").unlink()
    merge([a, b], tmp_path / "dst2")
    assert {g.object_id for g in load_dataset(tmp_path / "dst2").grasps} == {"mug_000"}


def test_merge_most_takes_each_pair_from_the_shard_that_kept_most(tmp_path):
    from dataset_tools.merge import merge

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(FIXTURE, a)
    shutil.copytree(FIXTURE, b)
    # a: its Panda mug_000 shard "kept" none (an unlucky first build); b: only that pair, as built
    path = a / "shards" / "mug_000__panda.json"
    stats = json.loads(path.read_text())
    path.write_text(json.dumps({**stats, "n_kept": 0}))
    (a / "shards" / "mug_000__panda.parquet").unlink(missing_ok=True)
    for p in (b / "shards").glob("*.json"):
        if p.stem != "mug_000__panda":
            p.unlink()
    assert stats["n_kept"] > 0
    from dataset_tools.merge import pick_shards

    assert pick_shards([a, b], ("allegro", "shadow", "panda"))["mug_000"]["panda"] == a  # first source wins
    picked = pick_shards([a, b], ("allegro", "shadow", "panda"), most=True)
    assert picked["mug_000"] == {"allegro": a, "shadow": a, "panda": b} and set(picked["cube_6cm"].values()) == {a}


def test_a_second_rejudge_into_one_folder_is_refused(tmp_path, capsys, held_lock):
    from dataset_tools.rejudge import main
    from mg_env.cli import run

    out = tmp_path / "dst"
    out.mkdir()
    with held_lock(out):  # what a running rejudge holds
        assert run(main, [str(FIXTURE), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is being written by another rejudge (pid 12345" in err and err.count("\n") == 1, err
    assert not (out / "shards").exists()
