"""The dataset build and recheck commands as a careless user meets them (issue 9): the folder is
locked, owned, finished only by its manifest, built with one set of parameters; bad arguments and
user errors give one clear line."""
import json
import re
import shutil
import warnings
from pathlib import Path

import pytest

from dataset_tools import build as B
from dataset_tools import recheck as R
from mg_env.cli import run
from mg_env.datasets import load_dataset, read_rows

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
TINY = ["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "1"]  # ~6 s of CPU


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One real build (Panda on the 4 cm cube, one grasp), asked with duplicated hands and objects."""
    out = tmp_path_factory.mktemp("tiny") / "ds"
    args = ["--hands", "panda", "panda", "--object-ids", "cube_4cm", "cube_4cm", "--grasps-per-object", "1"]
    assert B.main(args + ["--out", str(out)]) == 0
    return out


def _copy(src, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def _one_line_error(capsys):
    err = capsys.readouterr().err
    assert ": error: " in err and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("args", [["--objects", "0"], ["--objects", "-1"], ["--grasps-per-object", "0"],
                                  ["--grasps-per-object", "-3"], ["--seed", "-1"], ["--workers", "0"]])
def test_bad_numbers_are_argparse_errors(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as e:
        B.main(["--hands", "panda", "--out", str(tmp_path / "x")] + args)
    assert e.value.code == 2 and f"argument {args[0]}: must be >= " in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("per_hand", ["0", "-1"])
def test_recheck_bad_per_hand(capsys, per_hand):
    with pytest.raises(SystemExit) as e:
        R.main([str(FIXTURE), "--per-hand", per_hand])
    assert e.value.code == 2 and "argument --per-hand: must be >= 1" in capsys.readouterr().err


def test_user_errors_print_one_line(tmp_path, capsys):
    assert run(B.main, ["--hands", "pandaa", "--object-ids", "cube_4cm", "--out", str(tmp_path / "a")]) == 2
    assert "unknown hand(s) ['pandaa']" in _one_line_error(capsys)
    assert run(B.main, ["--hands", "panda", "--object-ids", "cube_5cm", "--out", str(tmp_path / "a")]) == 2
    assert "unknown object(s) ['cube_5cm']" in _one_line_error(capsys)
    f = tmp_path / "file.txt"
    f.write_text("mine")
    assert run(B.main, TINY + ["--out", str(f)]) == 2
    assert "is a file" in _one_line_error(capsys) and f.read_text() == "mine"
    assert run(B.main, ["--hands", "panda", "--objects", "100000", "--out", str(tmp_path / "a")]) == 2
    assert "the library has only" in _one_line_error(capsys)
    assert run(R.main, [str(tmp_path)]) == 2
    assert "not a finished dataset" in _one_line_error(capsys)
    assert not (tmp_path / "a").exists()


def test_foreign_folder_is_not_overwritten(tmp_path, capsys):
    mine = tmp_path / "my_project"
    mine.mkdir()
    (mine / "README.md").write_text("my notes")
    (mine / "stats.json").write_text("{}")
    assert run(B.main, TINY + ["--out", str(mine)]) == 2
    assert "not a dataset of dataset_tools.build" in _one_line_error(capsys)
    assert sorted(p.name for p in mine.iterdir()) == ["README.md", "stats.json"]
    assert (mine / "README.md").read_text() == "my notes"


def test_second_writer_is_refused(tmp_path, capsys, held_lock):
    out = tmp_path / "ds"
    out.mkdir()
    with held_lock(out):  # what a running build holds
        assert run(B.main, TINY + ["--out", str(out)]) == 2
        assert "is being written by another build (pid 12345" in _one_line_error(capsys)
    assert not (out / "shards").exists()


def test_duplicates_dropped_and_manifest_written_last(tiny):
    rows = read_rows(tiny / "grasps.parquet")
    assert len(rows) == 1 and len({r["grasp_id"] for r in rows}) == len(rows)
    assert sorted(p.name for p in (tiny / "shards").iterdir()) == ["cube_4cm__panda.json", "cube_4cm__panda.parquet"]
    m = json.loads((tiny / "manifest.json").read_text())
    assert m["build"]["hands"] == ["panda"] and m["build"]["objects"] == ["cube_4cm"] and m["build"]["seed"] == 0
    assert m["build"]["grasps_per_object"] == 1 and m["counts"] == {"grasps": 1, "conversations": m["counts"]["conversations"], "shards": 1}
    assert set(m["files"]) == {"grasps.parquet", "conversations.jsonl", "bounds.json", "stats.json", "README.md"}
    assert (tiny / "manifest.json").stat().st_mtime_ns >= max((tiny / f).stat().st_mtime_ns for f in m["files"])
    ds = load_dataset(tiny)
    assert ds.manifest["counts"]["conversations"] == len(ds.conversations) > 0


def test_build_killed_in_final_merge_is_not_a_dataset(tiny, tmp_path, monkeypatch, capsys):
    out = _copy(tiny, tmp_path)
    import mg_env.cache

    real = mg_env.cache.atomic_write_json

    def killed(path, obj):
        if Path(path).name == "bounds.json":
            raise KeyboardInterrupt("kill")
        real(path, obj)

    monkeypatch.setattr(mg_env.cache, "atomic_write_json", killed)
    (out / "conversations.jsonl").unlink()
    with pytest.raises(KeyboardInterrupt):
        B.main(TINY + ["--out", str(out)])
    monkeypatch.setattr(mg_env.cache, "atomic_write_json", real)
    capsys.readouterr()
    assert (out / "grasps.parquet").exists() and not (out / "manifest.json").exists()
    with pytest.raises(FileNotFoundError, match="no manifest.json: not a finished dataset"):
        load_dataset(out)
    assert run(R.main, [str(out)]) == 2
    assert "interrupted build" in _one_line_error(capsys)
    assert B.main(TINY + ["--out", str(out)]) == 0  # the same command finishes it
    assert len(load_dataset(out).conversations) == len(load_dataset(tiny).conversations)


def test_changed_or_truncated_files_are_refused(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    lines = (out / "conversations.jsonl").read_text().splitlines(keepends=True)
    (out / "conversations.jsonl").write_text("".join(lines[:-1]))
    with pytest.raises(ValueError, match="conversations.jsonl changed since the build"):
        load_dataset(out)
    (out / "bounds.json").unlink()
    with pytest.raises(ValueError, match="bounds.json is missing"):
        load_dataset(out)


def test_dataset_from_before_manifests_loads_with_a_warning_and_checked_counts(tmp_path):
    out = _copy(FIXTURE, tmp_path)
    (out / "manifest.json").unlink()
    (out / "build.json").unlink()
    stats = json.loads((out / "stats.json").read_text())
    with pytest.warns(UserWarning, match="built before manifests"):
        assert len(load_dataset(out).grasps) == stats["n_grasps"] > 0
    lines = (out / "conversations.jsonl").read_text().splitlines(keepends=True)
    (out / "conversations.jsonl").write_text("".join(lines[:5]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match=f"5 conversations on disk, but the stats.json says {stats['n_conversations']}"):
            load_dataset(out)


def test_other_parameters_refused_unless_force(tiny, tmp_path, capsys):
    out = _copy(tiny, tmp_path)
    before = (out / "grasps.parquet").read_bytes()
    assert run(B.main, TINY + ["--out", str(out), "--seed", "1"]) == 2
    assert "seed: dataset 0, now 1" in _one_line_error(capsys)
    assert run(B.main, ["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "2", "--out", str(out)]) == 2
    assert "grasps_per_object: dataset 1, now 2" in _one_line_error(capsys)
    assert run(B.main, TINY + ["--out", str(out), "--panda-candidates-factor", "3"]) == 2
    assert "params" in _one_line_error(capsys)
    assert (out / "grasps.parquet").read_bytes() == before
    assert B.main(TINY + ["--out", str(out), "--seed", "1", "--force"]) == 0
    shard = json.loads((out / "shards" / "cube_4cm__panda.json").read_text())
    assert shard["seed"] == B.shard_seed(1, "cube_4cm", "panda")
    assert "Seed 1;" in (out / "README.md").read_text() and load_dataset(out).manifest["build"]["seed"] == 1


def test_shard_without_candidates_says_why(tmp_path, capsys, isolated_library):
    import trimesh

    from dataset_tools.import_mesh import import_mesh

    apple = tmp_path / "apple.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=0.05).export(apple)  # 10 cm: wider than the gripper opens
    oid = import_mesh(apple, category="fruit", density=800)
    out = tmp_path / "ds"
    assert B.main(["--hands", "panda", "--object-ids", oid, "--grasps-per-object", "1", "--out", str(out)]) == 0
    why = re.search(r"no grasp: (the antipodal sampler produced no candidates: of \d+ rays into the object none met its far "
                    r"side within the 7\.4 cm opening \(\d+ met it wider\))", capsys.readouterr().err)  # what its rays measured
    assert why, "no measured reason in the log"
    card = (out / "README.md").read_text()
    assert "## Pairs with fewer than 1 grasps" in card and f"| {oid}__panda | 0 | 0 | 0 | {why.group(1)} |" in card


def _shard_or_die_once(object_id, hand, k, seed, out, params):
    """A stand-in for run_shard in a spawned worker: the first call kills its process, as a segfault would."""
    import os

    marker = Path(out) / "died_once"
    if not marker.exists():
        marker.write_text("")
        os._exit(1)
    stats = {"object_id": object_id, "hand": hand, "n_kept": 1}
    B.shard_path(out, object_id, hand, ".json").write_text(json.dumps(stats))
    return stats


def test_a_worker_that_dies_does_not_stop_the_build(tmp_path, capsys):
    from tqdm import tqdm

    (tmp_path / "shards").mkdir()
    args = [(o, "panda", 1, 0, str(tmp_path), None) for o in ("cube_4cm", "sphere_6cm", "cube_6cm")]
    finished = []
    B._run_pool(_shard_or_die_once, args, 2, finished.append, tqdm)
    assert (tmp_path / "died_once").exists()  # a worker did die
    assert sorted(s["object_id"] for s in finished) == ["cube_4cm", "cube_6cm", "sphere_6cm"]
    assert "restarting the pool" in capsys.readouterr().err


def test_build_with_a_margin_keeps_only_robust_grasps(tmp_path):
    """--robust K: every kept grasp also held in all K perturbed trials, and says so in its row; the
    shard's own filter counted each perturbed failure as a rejection."""
    out = tmp_path / "ds"
    assert B.main(TINY + ["--robust", "2", "--out", str(out)]) == 0
    rows = read_rows(out / "grasps.parquet")
    assert rows and all(r["robustness"] == 1.0 for r in rows)
    stats = json.loads((out / "shards" / "cube_4cm__panda.json").read_text())
    assert stats["params"]["robust"] == 2 and stats["n_kept"] == len(rows) <= stats["n_success"]
    assert load_dataset(out).grasps[0].robustness == 1.0
