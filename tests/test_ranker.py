"""The `ranked` agent: features of a grasp on the observed cloud, the choice among candidates, and its trainer."""
import json
from pathlib import Path

import numpy as np
import pytest

from agents.base import make_agent
from agents.base import Agent
from agents.evaluate import read_records
from agents.ranker import CLIP_CM, Ranked, grasp_features
from agents.train_ranker import main as train_ranker
from mg_env.cli import UsageError
from mg_env.grasp import Grasp
from mg_env.hands.surface import hand_points
from mg_env.reference_grasps import good_grasps

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"



@pytest.mark.parametrize("hand", ["allegro", "shadow", "panda"])
def test_features_have_one_length_per_hand_and_a_far_grasp_touches_nothing(hand, observe):
    obj, g = good_grasps()[hand]
    obs = observe(hand, obj)
    far = Grasp(hand, g.position + np.array([0.0, 0.0, 0.4]), g.rotation, g.joints)
    f, f_far = grasp_features(g, obs["points"], obs["normals"]), grasp_features(far, obs["points"], obs["normals"])
    assert f.shape == f_far.shape and np.isfinite(f).all() and np.isfinite(f_far).all()
    n_links = len(set(hand_points(g.spec).link_index.tolist()))
    links, links_far = f[:3 * n_links].reshape(-1, 3), f_far[:3 * n_links].reshape(-1, 3)
    assert np.all(links_far[:, 0] == 1.0)  # every link's nearest point clipped at CLIP_CM away
    assert np.all(links_far[:, 1:] == 0.0)  # nothing touching, nothing inside
    assert (links[:, 1] > 0).sum() >= 2  # the reference grasp touches with at least two links
    assert links[:, 0].min() < 0.5 / CLIP_CM


class Fixed(Agent):
    """Proposes the given grasps in order."""
    name, hands = "fixed", ("allegro",)

    def __init__(self, grasps):
        self.grasps = grasps

    def propose(self, obs, n):
        return self.grasps[:n]


def test_ranked_returns_the_highest_scored_candidate_and_the_first_of_equals(monkeypatch, observe):
    obj, g = good_grasps()["allegro"]
    obs = observe("allegro", obj)
    props = [Grasp("allegro", g.position + np.array([0.0, 0.0, dz]), g.rotation, g.joints) for dz in (0.3, 0.0, 0.2)]
    agent = Ranked({"allegro": None}, base=Fixed(props), order_weight=0.0)
    monkeypatch.setattr("agents.ranker.scores", lambda scorer, grasps, p, n: np.array([0.1, 0.9, 0.5]))
    assert agent.act(obs) is props[1]
    monkeypatch.setattr("agents.ranker.scores", lambda scorer, grasps, p, n: np.array([0.7, 0.7, 0.2]))
    assert agent.act(obs) is props[0]
    assert agent.stats()["grasps"] == 2 and agent.stats()["first_kept"] == 1
    with pytest.raises(ValueError, match="n_candidates"):
        Ranked({"allegro": None}, base=Fixed(props), n_candidates=0)


def test_order_weight_keeps_the_base_order_unless_the_classifier_outweighs_it(monkeypatch, observe):
    obj, g = good_grasps()["allegro"]
    obs = observe("allegro", obj)
    props = [Grasp("allegro", g.position + np.array([0.0, 0.0, dz]), g.rotation, g.joints) for dz in (0.3, 0.0, 0.2)]
    monkeypatch.setattr("agents.ranker.scores", lambda scorer, grasps, p, n: np.array([0.1, 0.9, 0.5]))
    assert Ranked({"allegro": None}, base=Fixed(props), order_weight=0.5).act(obs) is props[1]  # 0.1 < 0.9 - 0.5
    assert Ranked({"allegro": None}, base=Fixed(props), order_weight=1.0).act(obs) is props[0]  # 0.1 > 0.9 - 1.0
    for bad in (-0.1, float("inf"), float("nan"), "1", True):
        with pytest.raises(ValueError, match="order_weight"):
            Ranked({"allegro": None}, base=Fixed(props), order_weight=bad)


def labels_line(level, logit, success, on_part=None, iou=None):
    n = len(logit)
    return {"id": f"x{len(logit)}{level}{logit}", "hand": "allegro", "level": level, "logit": logit,
            "success": success, "on_part": on_part or [None] * n, "finger_jaccard": iou or [None] * n,
            "cd_cm": [1.0] * n, "pen_cm": [0.0] * n}


def test_the_order_weight_chosen_is_the_best_held_that_keeps_the_intention(tmp_path):
    from agents.tune_ranked import main as tune

    # the classifier prefers the 2nd candidate everywhere: it holds, but misses the named part
    recs = [labels_line("mid", [0.0, 1.0], [False, True], on_part=[True, False]),
            labels_line("high", [0.0, 1.0], [False, True], iou=[1.0, 1.0]),
            labels_line("low", [0.0, 2.0], [False, True])]
    (tmp_path / "labels.0.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert tune(["--command", "choose", "--out", str(tmp_path)]) == 0
    choice = json.loads((tmp_path / "choice.json").read_text())
    tried = {r["weight"]: r["mean"] for r in choice["tried"]}
    assert tried[0.0]["success"] == 1.0 and tried[0.0]["on_part"] == 0.0  # the classifier alone: held, off the part
    assert choice["first_candidate"]["success"] == 0.0 and choice["first_candidate"]["on_part"] == 1.0
    # w = 1 ties the mid and high requests (kept: the first), and the low one still moves: Suc. 1/3, part hit kept
    assert choice["chosen"] == 1.0 and tried[1.0]["success"] == pytest.approx(1 / 3) and tried[1.0]["on_part"] == 1.0
    assert (tmp_path / "choice.png").stat().st_size > 0
    with pytest.raises(UsageError, match="no labels"):
        tune(["--command", "choose", "--out", str(tmp_path / "empty")])


@pytest.mark.slow
def test_the_tuner_judges_every_candidate_as_the_evaluation_does_and_resumes(tmp_path, isolated_library):
    from agents.tune_ranked import FIGURES, main as tune

    args = ["--command", "label", "--dataset", str(FIXTURE), "--out", str(tmp_path), "--split", "train", "--limit", "1",
            "--shard", "0/3"]
    assert tune(args) == 0
    recs = read_records(tmp_path / "labels.0.jsonl")
    assert len(recs) == 1 and 1 <= len(recs[0]["logit"]) <= 8
    assert all(len(recs[0][f]) == len(recs[0]["logit"]) for f in FIGURES)
    assert all(isinstance(x, bool) for x in recs[0]["success"]) and all(c >= 0 for c in recs[0]["cd_cm"])
    assert tune(args) == 0 and read_records(tmp_path / "labels.0.jsonl") == recs  # resumed: nothing judged twice
    # the LLM scores the same candidates (a log-probability each, <= 0), with retrieval's text distance of each
    assert tune(["--command", "llm"] + args[2:]) == 0
    (scored,) = read_records(tmp_path / "llm.0.jsonl")
    assert scored["id"] == recs[0]["id"] and len(scored["llm"]) == len(scored["d_text"]) == len(recs[0]["logit"])
    assert all(x <= 0 for x in scored["llm"]) and all(-1e-6 <= d <= 2 for d in scored["d_text"])
    assert tune(["--command", "choose", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "choice.json").read_text())["llm_weights"]
    # its first candidate is the retrieval agent's grasp, and got the evaluation's verdict and figures
    from agents.evaluate import main as evaluate

    assert evaluate(["--agent", "retrieval", "--agent-arg", f"dataset={FIXTURE}", "--agent-arg", "leave_out_query=true",
                     "--dataset", str(FIXTURE), "--split", "train", "--limit", "1", "--hands", recs[0]["hand"], "--out", str(tmp_path / "eval"),
                     "--no-progress"]) == 0
    ev = {r["id"]: r for r in read_records(tmp_path / "eval" / "records.jsonl")}[recs[0]["id"]]
    assert [recs[0][f][0] for f in FIGURES] == [ev[f] for f in FIGURES]


@pytest.mark.slow
def test_trainer_labels_by_physics_resumes_fits_and_the_agent_loads(tmp_path, isolated_library, observe):
    out = tmp_path / "ranker"
    args = ["--command", "label", "--dataset", str(FIXTURE), "--out", str(out), "--shard", "0/5"]
    assert train_ranker(args) == 0
    recs = read_records(out / "labels.0.jsonl")
    assert recs and all(1 <= len(r["grasps"]) == len(r["held"]) <= 8 for r in recs)
    assert len({(r["hand"], r["object"]) for r in recs}) == 1  # one of the fixture's 5 pairs
    assert train_ranker(args) == 0 and read_records(out / "labels.0.jsonl") == recs  # resumed: nothing labelled twice
    with pytest.raises(UsageError, match="no val requests"):  # the fixture has no val split: no choice on train
        train_ranker(["--command", "fit", "--dataset", str(FIXTURE), "--out", str(out)])
    lines = [json.dumps({**r, "split": "val" if k % 2 else "train"}) + "\n" for k, r in enumerate(recs)]
    (out / "labels.0.jsonl").write_text("".join(lines))
    assert train_ranker(["--command", "fit", "--dataset", str(FIXTURE), "--out", str(out)]) == 0
    cfg = json.loads((out / "config.json").read_text())
    hand = recs[0]["hand"]
    assert set(cfg["n_features"]) == {hand} and cfg["chosen"][hand]["weight_decay"] in cfg["weight_decays"]
    # a label with a margin: the transfers that held once, judged again under perturbations; never more held
    assert train_ranker(["--command", "margin", "--out", str(out)]) == 0
    margins = read_records(out / "margins.0.jsonl")
    assert [m["id"] for m in margins] == [r["id"] for r in recs]
    from agents.train_ranker import with_target

    strict = with_target(read_records(out / "labels.0.jsonl"), out, "margin")
    assert all(not m or h for r, s_ in zip(recs, strict) for h, m in zip(r["held"], s_["held"]))
    assert all(m == 0.0 for r, mr in zip(recs, margins) for h, m in zip(r["held"], mr["margin"]) if not h)
    assert train_ranker(["--command", "fit", "--dataset", str(FIXTURE), "--out", str(out), "--target", "margin"]) == 0
    assert json.loads((out / "config.json").read_text())["target"] == "margin"
    agent = make_agent("ranked", checkpoint=out, base_args={"dataset": str(FIXTURE), "cache": False})
    obs = observe(hand, recs[0]["object"])
    obs["instruction"] = recs[0]["instruction"]
    from agents.fitted import candidates

    cands = [c.to_vector() for c in candidates(agent.base, obs, 8)]
    assert any(np.allclose(agent.act(obs).to_vector(), c) for c in cands)
