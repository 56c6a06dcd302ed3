"""A results table compares like with like: runs of one dataset (checksum), split, protocol, engine and
geometry; an agent reading ground truth is marked; a retrieval index on the scored split is refused;
robust Suc. (K perturbed trials) is reported beside Suc."""
import json
import shutil
from pathlib import Path

import pytest

from agents.evaluate import main
from agents.report import main as report

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def _run(tmp_path, name, *extra):
    out = tmp_path / name
    assert main(["--dataset", str(FIXTURE), "--split", "all", "--hands", "panda", "--limit", "1", "--out", str(out),
                 "--no-progress", *extra]) == 0
    return out


def test_robust_success_and_the_oracle_mark_reach_the_table(tmp_path, capsys):
    oracle = _run(tmp_path, "oracle", "--agent", "oracle", "--robust", "2")
    s = json.loads((oracle / "summary.json").read_text())
    assert s["meta"]["reads_ground_truth"] and s["meta"]["robust_k"] == 2
    assert s["average"]["robust_success"]["n"] == 1 and 0.0 <= s["average"]["robust_success"]["mean"] <= 1.0
    assert "oracle (reads ground truth)" in (oracle / "table.md").read_text()
    assert "robust Suc." in (oracle / "table.md").read_text()
    rnd = _run(tmp_path, "random", "--agent", "random")
    capsys.readouterr()
    assert report([str(oracle), str(rnd)]) == 0
    assert "| random |" in capsys.readouterr().out


def test_report_refuses_runs_of_other_samples_or_judges(tmp_path):
    a = _run(tmp_path, "a", "--agent", "random")
    b = _run(tmp_path, "b", "--agent", "random", "--protocol", "six_directions")
    with pytest.raises(ValueError, match="runs differ in protocol"):
        report([str(a), str(b)])
    c = tmp_path / "c"
    shutil.copytree(a, c)
    doc = json.loads((c / "summary.json").read_text())
    doc["meta"]["geometry"] = {k: "0" * 16 for k in doc["meta"]["geometry"]}
    (c / "summary.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="other geometry"):
        report([str(a), str(c)])
    doc["meta"]["geometry"], doc["meta"]["dataset_sha256"] = {}, "f" * 64
    (c / "summary.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="runs differ in dataset_sha256"):
        report([str(a), str(c)])


def test_retrieval_indexed_on_the_scored_split_is_refused(tmp_path):
    with pytest.raises(ValueError, match="retrieval index is built from the 'all' split of the same dataset"):
        _run(tmp_path, "r", "--agent", "retrieval", "--agent-arg", f"dataset={FIXTURE}", "--agent-arg", "split=all")
    _run(tmp_path, "loo", "--agent", "retrieval", "--agent-arg", f"dataset={FIXTURE}", "--agent-arg", "split=all",
         "--agent-arg", "leave_out_query=true")  # the query object never retrieved: allowed


def test_a_second_evaluate_into_the_same_folder_is_refused(tmp_path):
    """Two runs into one folder would record each sample twice: the second is refused, naming the holder."""
    import fcntl

    out = tmp_path / "run"
    out.mkdir()
    with open(out / ".lock", "a+") as held:  # what a running agents.evaluate holds
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("pid 4242 since now\n")
        held.flush()
        with pytest.raises(ValueError, match=r"being written by another agents.evaluate run \(pid 4242"):
            main(["--agent", "random", "--dataset", str(FIXTURE), "--split", "all", "--hands", "panda",
                  "--limit", "1", "--out", str(out), "--no-progress"])
    assert not (out / "records.jsonl").exists()
