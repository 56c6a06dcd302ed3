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
from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.grasp import Grasp
from mg_env.hands.surface import hand_points
from mg_env.reference_grasps import good_grasps

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def observe(hand: str, obj: str) -> dict:
    env = MultiGraspEnv(hand=hand, objects=[obj], split=None, metrics=None)
    try:
        return env.reset(seed=0, options={"object": obj})[0]
    finally:
        env.close()


@pytest.mark.parametrize("hand", ["allegro", "shadow", "panda"])
def test_features_have_one_length_per_hand_and_a_far_grasp_touches_nothing(hand):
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


def test_ranked_returns_the_highest_scored_candidate_and_the_first_of_equals(monkeypatch):
    obj, g = good_grasps()["allegro"]
    obs = observe("allegro", obj)
    props = [Grasp("allegro", g.position + np.array([0.0, 0.0, dz]), g.rotation, g.joints) for dz in (0.3, 0.0, 0.2)]
    agent = Ranked({"allegro": None}, base=Fixed(props))
    monkeypatch.setattr("agents.ranker.scores", lambda scorer, grasps, p, n: np.array([0.1, 0.9, 0.5]))
    assert agent.act(obs) is props[1]
    monkeypatch.setattr("agents.ranker.scores", lambda scorer, grasps, p, n: np.array([0.7, 0.7, 0.2]))
    assert agent.act(obs) is props[0]
    assert agent.stats()["grasps"] == 2 and agent.stats()["first_kept"] == 1
    with pytest.raises(ValueError, match="n_candidates"):
        Ranked({"allegro": None}, base=Fixed(props), n_candidates=0)


@pytest.mark.slow
def test_trainer_labels_by_physics_resumes_fits_and_the_agent_loads(tmp_path, isolated_library):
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
