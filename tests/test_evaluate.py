"""The evaluation gives known answers on known agents, resumes, is deterministic, and refuses bad input."""
import json
from pathlib import Path

import numpy as np
import pytest

from agents.base import make_agent
from agents.evaluate import evaluate, intention, main, read_records
from agents.report import average_rate_interval, bootstrap_mean, replace_between_markers, table_markdown, wilson
from agents.samples import Sample, load_samples, subset

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


@pytest.fixture(scope="module")
def samples():
    """Two samples per hand of the fixture (it has no test split: all of its objects are used)."""
    return subset(load_samples(FIXTURE, "all"), 2, seed=0)


def test_samples_are_final_grasp_requests_with_their_ground_truth():
    from mg_env.datasets import load_dataset

    ds = load_dataset(FIXTURE)
    all_s = load_samples(FIXTURE, "all")
    assert len(all_s) == len(ds.conversations) and load_samples(FIXTURE, "test") == []
    for s in all_s:
        conv = next(c for c in ds.conversations if c.id == s.id)
        g = ds.grasp(conv.grasp_ids[-1])
        assert (s.hand, s.object_id) == (g.hand, g.object_id)
        np.testing.assert_array_equal(s.gt_vector, g.vector)
        last_human = [t["value"] for t in conv.conversations if t["from"] == "human"][-1].replace("<point>", "").strip()
        assert s.instruction.endswith(last_human) and "<point>" not in s.instruction
        assert (s.named_part is not None) == (s.level == "mid")
        if conv.type == "cross_hand":
            assert s.level == "low"  # "What about the Panda gripper?" names no part
    sub = subset(all_s, 2, seed=0)
    assert sub == subset(all_s, 2, seed=0) and len(sub) == 6


def test_oracle_gets_cd_zero_and_the_datasets_own_success(samples, tmp_path):
    """CD 0 exactly; success and penetration as a fresh env judges the stored grasps (an independent
    path: plain MultiGraspEnv, no agent, no evaluation code)."""
    from mg_env.datasets import load_dataset
    from mg_env.envs.grasp_env import MultiGraspEnv

    summary = evaluate(make_agent("oracle"), samples, tmp_path, seed=0, progress=False)
    recs = {r["id"]: r for r in read_records(tmp_path / "records.jsonl")}
    assert len(recs) == len(samples)
    ds = load_dataset(FIXTURE)
    for hand in ("allegro", "shadow", "panda"):
        mine = [s for s in samples if s.hand == hand]
        env = MultiGraspEnv(hand=hand, objects=sorted({s.object_id for s in mine}))
        ok = []
        for s in mine:
            env.reset(seed=0, options={"object": s.object_id})
            ok.append(env.step(s.gt_vector)[4]["success"])
            assert recs[s.id]["cd_cm"] == 0.0
            # as stored when the fixture was built, within 0.01 cm: the value differs by a hair
            # across machines (seen: 0.0430 there, 0.0419 cm here)
            assert recs[s.id]["pen_cm"] == pytest.approx(ds.grasp(s.grasp_id).penetration_cm, abs=0.01)
        env.close()
        assert [recs[s.id]["success"] for s in mine] == ok
        assert summary["hands"][hand]["success"]["mean"] == pytest.approx(np.mean(ok))
        assert summary["hands"][hand]["cd_cm"]["mean"] == 0.0
    for f in ("summary.json", "summary.csv", "table.md", "bars.png", "run.json"):
        assert (tmp_path / f).stat().st_size > 0


def test_far_agent_fails_everywhere_with_a_large_cd(samples, tmp_path):
    summary = evaluate(make_agent("far"), samples, tmp_path, seed=0, progress=False)
    for hand, block in summary["hands"].items():
        assert block["success"]["mean"] == 0.0 and block["success"]["hi"] < 0.9
        assert block["cd_cm"]["mean"] > 20.0
    assert all(r["failure"] for r in read_records(tmp_path / "records.jsonl"))


def test_resumes_and_is_deterministic(samples, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    evaluate(make_agent("random"), samples, a, seed=5, progress=False)
    # b: an interrupted run: half the records and a torn line, then resumed
    evaluate(make_agent("random"), samples[:3], b, seed=5, progress=False)
    with open(b / "records.jsonl", "ab") as f:
        f.write(b'{"id": "torn')
    evaluate(make_agent("random"), samples, b, seed=5, progress=False)

    def key(path):
        return {r["id"]: {k: v for k, v in r.items() if k not in ("time_s", "wall_s", "sim_wall_s")}
                for r in read_records(path / "records.jsonl")}

    ra, rb = key(a), key(b)
    assert len(rb) == len(samples) and ra == rb
    with pytest.raises(ValueError, match="other settings.*seed"):
        evaluate(make_agent("random"), samples, a, seed=6, progress=False)


def test_intention_scores():
    s = Sample("x", "allegro", "mug_000", "mug", "train", "mid", "", "g", (0.0,), "handle", None)
    assert intention(s, {"thumb": ["handle"], "index": ["handle"], "middle": ["body"]}) == (True, None)
    assert intention(s, {"thumb": ["body"], "index": ["body"], "middle": ["handle"]}) == (False, None)
    assert intention(s, {}) == (False, None)
    h = Sample("y", "allegro", "mug_000", "mug", "train", "high", "", "g", (0.0,), None, ("index", "thumb"))
    assert intention(h, {"thumb": ["body"], "index": ["body"], "middle": ["body"]}) == (None, pytest.approx(2 / 3))
    assert intention(h, {"ring": ["body"]}) == (None, 0.0)


def test_intervals_and_tables(tmp_path):
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and 0.2 < hi < 0.35
    lo, hi = wilson(5, 10)
    assert lo < 0.5 < hi
    lo, hi = bootstrap_mean([np.ones(5), np.zeros(5)])
    assert lo == hi == 0.5  # equal hand weights; no spread inside either hand
    # the average success: Wilson with the pooled n for equal hands, never 0-0 for a row of failures
    assert average_rate_interval([np.zeros(20)] * 3) == pytest.approx(wilson(0, 60))
    assert average_rate_interval([np.ones(10), np.zeros(30)])[0] < 0.5 < average_rate_interval([np.ones(10), np.zeros(30)])[1]
    summary = {"agent": "x", "n": 1, "hands": {}, "average": {}}
    for blk in (summary["hands"].setdefault("allegro", {}), summary["average"]):
        for f in ("cd_cm", "pen_cm", "success", "q1", "on_part", "finger_jaccard", "time_s"):
            blk[f] = {"mean": 0.5, "lo": 0.4, "hi": 0.6, "n": 1}
    md = table_markdown([summary])
    assert "| x | 0.50 | 0.50 | 0.50 | 0.500 | 0.50 |" in md and "Allegro CD" in md
    doc = tmp_path / "r.md"
    doc.write_text("head\n<!-- table:start -->\nold\n<!-- table:end -->\ntail\n")
    replace_between_markers(doc, md)
    text = doc.read_text()
    assert "old" not in text and text.startswith("head") and text.endswith("tail\n") and "| x |" in text


def test_cli_end_to_end_and_clear_errors(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--dataset", str(FIXTURE), "--split", "all", "--limit", "1", "--out", str(out), "--no-progress"]
    assert main(["--agent", "random", *args]) == 0
    assert "| random |" in capsys.readouterr().out
    assert len(read_records(out / "records.jsonl")) == 3
    assert json.loads((out / "summary.json").read_text())["meta"]["split"] == "all"
    with pytest.raises(ValueError, match="unknown agent"):
        main(["--agent", "nope", *args])
    with pytest.raises(ValueError, match="unknown hand 'ability'"):
        main(["--agent", "random", "--hands", "ability", *args])
    with pytest.raises(ValueError, match="--checkpoint: .* does not exist"):
        main(["--agent", "cvae", "--checkpoint", str(tmp_path / "none"), *args])
    with pytest.raises(ValueError, match="no 'test' samples"):
        main(["--agent", "random", *args[:2], "--split", "test", *args[4:]])
    with pytest.raises(ValueError, match=r"supports hands \['panda'\]"):
        main(["--agent", "retrieval", "--agent-arg", f"dataset={FIXTURE}", "--agent-arg", "split=all",
              "--agent-arg", 'hands=["panda"]', *args])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["retrieval", "synthesis"])
def test_baselines_run_end_to_end(name, samples, tmp_path):
    kwargs = {"retrieval": {"dataset": str(FIXTURE), "split": "all", "objects": ["cube_6cm"]},
              "synthesis": {"batch": 4, "steps": 10, "panda_candidates": 2}}[name]
    summary = evaluate(make_agent(name, **kwargs), samples, tmp_path, seed=0, progress=False)
    assert summary["n"] == len(samples)
    for block in summary["hands"].values():
        assert np.isfinite(block["cd_cm"]["mean"]) and 0.0 <= block["success"]["mean"] <= 1.0


@pytest.mark.slow
def test_vector_envs_give_the_same_records(samples, tmp_path):
    """Rollouts through mg_env.make_vec (2 envs in processes) score exactly like one env."""
    one = evaluate(make_agent("oracle"), samples, tmp_path / "one", seed=0, progress=False)
    two = evaluate(make_agent("oracle"), samples, tmp_path / "two", seed=0, progress=False, num_envs=2)
    fields = ("success", "failure", "cd_cm", "pen_cm", "q1", "fingers", "grasp")
    ra, rb = (sorted(read_records(p / "records.jsonl"), key=lambda r: r["id"]) for p in (tmp_path / "one", tmp_path / "two"))
    assert [[r[f] for f in fields] for r in ra] == [[r[f] for f in fields] for r in rb]
    assert one["average"]["success"] == two["average"]["success"]


def test_second_judge_scores_through_the_same_command(samples, tmp_path):
    """--engine mujoco: the same samples judged by MuJoCo (same protocol); far away fails there too."""
    few = [s for s in samples if s.hand == "panda"][:1]
    summary = evaluate(make_agent("oracle"), few, tmp_path / "oracle", seed=0, progress=False, engine="mujoco")
    assert summary["n"] == 1
    run = json.loads((tmp_path / "oracle" / "run.json").read_text())
    assert run["engine"] == "mujoco"
    far = evaluate(make_agent("far"), few, tmp_path / "far", seed=0, progress=False, engine="mujoco")
    assert far["hands"]["panda"]["success"]["mean"] == 0.0
