"""Long jobs lose nothing: a killed build's workers die with it, a corrupted or foreign shard is found
and rebuilt, and a rerun over a bad shard never leaves a dataset that loaded before unloadable."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from dataset_tools import build as B
from mg_env.datasets import load_dataset

PARAMS = {"batch": 8, "steps": 30, "max_rounds": 1}  # tiny budgets: seconds per shard
OBJS, HANDS = ["cube_4cm"], ["panda"]


def _rows(d: Path) -> list[dict]:
    return pq.read_table(d / "grasps.parquet").to_pylist()


def test_a_corrupted_shard_is_rebuilt_and_the_old_dataset_stays_loadable(tmp_path):
    out = tmp_path / "ds"
    B.build(HANDS, OBJS, 2, out, seed=3, params=PARAMS, progress=False)
    before = _rows(out)
    shard = B.shard_path(out, OBJS[0], HANDS[0], ".parquet")
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte
    shard.write_bytes(bytes(data[: len(data) - 7]))  # and a torn end
    assert B._unusable_shards(out, json.loads((out / "build.json").read_text()))
    B.build(HANDS, OBJS, 2, out, seed=3, params=PARAMS, progress=False)
    assert _rows(out) == before  # rebuilt from the same seed: the same grasps
    assert len(load_dataset(out).grasps) == len(before)


def test_a_foreign_shard_is_not_adopted(tmp_path):
    out = tmp_path / "ds"
    B.build(HANDS, OBJS, 1, out, seed=3, params=PARAMS, progress=False)
    request = json.loads((out / "build.json").read_text())
    stats = B.shard_path(out, OBJS[0], HANDS[0], ".json")
    stats.write_text(json.dumps({**json.loads(stats.read_text()), "seed": 12345}))  # what a killed seed's worker writes
    assert list(B._unusable_shards(out, request).values()) == ["cube_4cm__panda: built with other parameters or seed"]


@pytest.mark.slow
def test_a_killed_builds_workers_die_with_it(tmp_path):
    """kill -9 of the build while its pool works: no worker lives on to write into the folder."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "dataset_tools.build", "--object-ids", "cube_4cm", "sphere_6cm", "--hands", "panda",
           "--grasps-per-object", "2", "--workers", "2", "--seed", "0", "--out", str(out)]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def children() -> list[int]:
        pids = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == parent.pid:
                        pids.append(int(d.name))
                except (OSError, IndexError, ValueError):
                    pass
        return pids

    deadline = time.time() + 120
    while len(children()) < 2 and time.time() < deadline and parent.poll() is None:
        time.sleep(0.2)
    workers = children()
    assert len(workers) >= 2, "the pool never started"
    time.sleep(2.0)  # the workers are importing / synthesising
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    # a worker still starting up (a loaded machine: 13 s at load 11 on 2 cores) dies at its pool initializer;
    # without _die_with_parent one computes its shard for minutes (default budgets)
    deadline = time.time() + 40
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [p for p in workers if Path(f"/proc/{p}").exists()
                 and (Path(f"/proc/{p}") / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert not alive, f"workers {alive} outlived the killed build"


# --- issue 28: no silent garbage from shards, no torn line that crashes a resume, every leftover removed --
import shutil  # noqa: E402
import warnings  # noqa: E402

import trimesh  # noqa: E402

from agents import evaluate as E  # noqa: E402
from dataset_tools import import_mesh as IM  # noqa: E402
from dataset_tools import merge as M  # noqa: E402
from mg_env.cli import run  # noqa: E402
from mg_env.datasets import GeometryWarning, object_geometry, read_rows, write_manifest, write_parquet  # noqa: E402

TWO = ["cube_4cm", "sphere_6cm"]
FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """A finished 2-object Panda dataset (1 grasp each), built once; tests work on copies."""
    out = tmp_path_factory.mktemp("built") / "ds"
    B.build(HANDS, TWO, 1, out, seed=5, params=PARAMS, progress=False)
    return out


def _copy(built: Path, tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    shutil.copytree(built, out, ignore=shutil.ignore_patterns(".lock"))
    return out


def _ids(d: Path) -> list[str]:
    return sorted(r["grasp_id"] for r in _rows(d))


def test_a_shard_holding_another_shards_rows_or_a_wrong_count_is_rebuilt(built, tmp_path):
    out = _copy(built, tmp_path)
    before = _ids(out)
    cube, sphere = (B.shard_path(out, o, "panda", ".parquet") for o in TWO)
    shutil.copyfile(sphere, cube)  # a shard's parquet replaced by another's, then --reannotate
    stats = B.shard_path(out, "sphere_6cm", "panda", ".json")
    stats.write_text(json.dumps({**json.loads(stats.read_text()), "n_kept": 99}))  # and a count edited
    bad = B._unusable_shards(out, json.loads((out / "build.json").read_text()))
    assert bad == {"cube_4cm__panda": "cube_4cm__panda: ValueError: cube_4cm__panda: holds rows of another shard "
                                      "(sphere_6cm__panda)",
                   "sphere_6cm__panda": "sphere_6cm__panda: ValueError: sphere_6cm__panda: its .json says n_kept=99 "
                                        "but its rows number 1"}
    B.build(HANDS, TWO, 1, out, seed=5, params=PARAMS, progress=False, reannotate_shards=True)
    assert _ids(out) == before and len(set(before)) == len(before)  # rebuilt from the seed: no duplicate
    assert json.loads((out / "stats.json").read_text())["per_hand"]["panda"]["grasps"] == len(before)


def test_finalize_refuses_a_bad_shard_and_keeps_the_old_manifest(built, tmp_path):
    out = _copy(built, tmp_path)
    stats = B.shard_path(out, "cube_4cm", "panda", ".json")
    stats.write_text(json.dumps({**json.loads(stats.read_text()), "n_kept": 99}))
    with pytest.raises(ValueError, match=r"cube_4cm__panda: its .json says n_kept=99 but its rows number 1"):
        B.finalize(out, TWO, HANDS, 5)
    assert "n_kept=99" not in (out / "README.md").read_text() and len(load_dataset(out).grasps) == 2


def _rewrite(out: Path, rows: list[dict] | None = None, stats: dict | None = None) -> None:
    """Files as an older build could have written them, with a manifest that agrees (checksums pass)."""
    if rows is not None:
        write_parquet(out / "grasps.parquet", rows)
    if stats is not None:
        (out / "stats.json").write_text(json.dumps(stats))
    m = json.loads((out / "manifest.json").read_text())
    write_manifest(out, m["build"], {**m["counts"], "grasps": len(read_rows(out / "grasps.parquet"))}, m["geometry"])


def test_loading_refuses_duplicate_grasp_ids_and_counts_that_disagree(built, tmp_path):
    out = _copy(built, tmp_path)
    rows = read_rows(out / "grasps.parquet")
    _rewrite(out, rows=rows + rows[:1])
    with pytest.raises(ValueError, match=r"grasp id\(s\) \['cube_4cm:panda:0000'\] appear more than once"):
        load_dataset(out)
    out = _copy(built, tmp_path / "b")
    stats = json.loads((out / "stats.json").read_text())
    stats["per_hand"]["panda"]["grasps"] = 101
    _rewrite(out, stats=stats)
    with pytest.raises(ValueError, match="stats.json .and the card. count 101 panda grasps, grasps.parquet holds 2"):
        load_dataset(out)


def test_a_resume_removes_the_temp_files_a_killed_build_left(built, tmp_path):
    out = _copy(built, tmp_path)
    left = [out / "grasps.parquet.x1y2.tmp", out / "shards" / "cube_4cm__panda.parquet.z3.tmp"]
    for p in left:
        p.write_bytes(b"half")
    B.build(HANDS, TWO, 1, out, seed=5, params=PARAMS, progress=False)
    assert not any(p.exists() for p in left) and not list(out.rglob("*.tmp"))


def test_merge_takes_the_hands_it_is_given(built, tmp_path, capsys):
    assert run(M.main, [str(built), "--out", str(tmp_path / "m"), "--hands", "panda"]) == 0
    assert _ids(tmp_path / "m") == _ids(built) and (tmp_path / "m" / "manifest.json").exists()
    capsys.readouterr()
    for hands, named in ((["allegro"], "no object is finished for all hands ['allegro']"),
                         (["pandaa"], "--hands: unknown hand(s) ['pandaa']")):
        assert run(M.main, [str(built), "--out", str(tmp_path / "m2"), "--hands", *hands]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and named in err


@pytest.mark.parametrize("flag, value", [("--limit", "0"), ("--num-envs", "0"), ("--num-envs", "-1")])
def test_evaluate_refuses_zero_samples_or_envs(flag, value, tmp_path, capsys):
    argv = ["--agent", "random", "--dataset", str(FIXTURE), "--out", str(tmp_path / "e"), flag, value]
    assert run(E.main, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"argument {flag}: must be >= 1, got {value}" in err


def test_a_torn_first_record_is_dropped_and_judged_again(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--agent", "random", "--dataset", str(FIXTURE), "--split", "all", "--limit", "1", "--out", str(out),
            "--no-progress"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GeometryWarning)
        assert E.main(argv) == 0
        path = out / "records.jsonl"
        lines = path.read_bytes().splitlines(keepends=True)
        want = sorted(json.loads(x)["id"] for x in lines)
        path.write_bytes(lines[0][: len(lines[0]) // 2] + b"".join(lines[1:]))  # torn, the next appended onto it
        (out / "summary.json.k1ll.tmp").write_text("{")  # and a temp file of a killed atomic write
        assert len(E.read_records(path)) == len(lines) - 2  # the torn line and the one joined to it
        assert E.main(argv) == 0
    got = [json.loads(x) for x in path.read_bytes().splitlines()]  # every line is JSON again
    assert sorted(r["id"] for r in got) == want
    assert json.loads((out / "summary.json").read_text())["n"] == len(want) and not list(out.glob("*.tmp"))


@pytest.mark.usefixtures("isolated_library")
def test_a_dataset_on_an_overwritten_import_warns_naming_the_object(tmp_path, capsys):
    small, large = tmp_path / "small.stl", tmp_path / "large.stl"
    trimesh.creation.box((0.04, 0.04, 0.04)).export(small)
    trimesh.creation.box((0.05, 0.04, 0.03)).export(large)
    IM.import_mesh(small, category="block", object_id="block_x", density=500)
    out = tmp_path / "ds"
    B.build(HANDS, ["block_x"], 1, out, seed=0, params=PARAMS, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", GeometryWarning)
        load_dataset(out)  # the geometry it was built on: no warning
    assert run(IM.main, [str(large), "--category", "block", "--id", "block_x", "--density", "500", "--overwrite"]) == 0
    assert "note: block_x replaced; datasets built on its old geometry warn when loaded" in capsys.readouterr().err
    with pytest.warns(GeometryWarning, match=r"1 of 1 objects have other geometry here .*\(block_x\)"):
        load_dataset(out)  # in this process too: the import cleared load_asset's cache
