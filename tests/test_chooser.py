"""The `chosen` agent: a chooser among retrieval's transfers that reads the request, and its trainer."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.base import make_agent
from agents.chooser import FEATURES, MATCHES, Chooser, SourceAnnotations, candidate_features, save_chooser
from agents.evaluate import append_record
from agents.train_chooser import choices, main as train_chooser, tensors, train, utility
from mg_env.cli import UsageError

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # the fixture predates recorded object geometry


def part_requests(n: int, seed: int, k: int = 8) -> list[dict]:
    """Mid-level requests in which exactly the candidates whose source part matches best (reader column 0) touch
    the named part; every candidate holds, and the log-odds and text distance are noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = rng.normal(size=(k, MATCHES))
        out.append({"id": f"r{i}", "hand": "allegro", "logit": rng.normal(size=k).tolist(), "d_text": rng.uniform(0, .3, k).tolist(),
                    "minilm": m.tolist(), "success": [True] * k, "on_part": (m[:, 0] == m[:, 0].max()).tolist(),
                    "finger_jaccard": [None] * k})
    return out


def test_the_chooser_learns_to_follow_the_reader_and_cannot_without_one():
    fit_on, held = part_requests(400, 0), part_requests(200, 1)
    hit = lambda reader: np.mean([r["on_part"][j] for r, j in zip(held, choices(train(tensors(fit_on, reader)),  # noqa: E731
                                                                                      tensors(held, reader)))])
    assert hit("minilm") > 0.95  # held-out requests
    assert hit("none") < 0.3  # chance is 1/8: nothing but the reader's match tells the candidates apart


def test_the_target_is_held_plus_the_intention_that_the_request_names():
    low = {"success": [True, False], "on_part": [None, None], "finger_jaccard": [None, None]}
    mid = {"success": [True, True], "on_part": [False, True], "finger_jaccard": [None, None]}
    high = {"success": [False, True], "on_part": [None, None], "finger_jaccard": [1.0, 0.5]}
    assert utility(low).tolist() == [1, 0] and utility(mid).tolist() == [1, 2] and utility(high).tolist() == [1, 1.5]
    f = candidate_features([20.0, -1.0], [0.0, 0.1], {})
    assert f.shape == (2, len(FEATURES)) and f[0, 0] == 10.0 and f[1, 1] == 1 and not f[:, 3:].any()  # clipped; place


def test_the_agent_returns_the_candidate_its_chooser_scores_highest(tmp_path, observe):
    model = Chooser()
    with torch.no_grad():  # only the reader's contact-text match counts
        model.linear.weight.zero_()
        model.linear.weight[0, FEATURES.index("minilm_contacts")] = 1.0
    config = {"reader": "minilm", "ranker": "agents/checkpoints/ranker_v4", "dataset": str(FIXTURE), "n_candidates": 8}
    save_chooser(model, tmp_path / "c", config)
    agent = make_agent("chosen", checkpoint=tmp_path / "c", cache=False)
    obs = observe("allegro", "cube_6cm")
    obs["instruction"] = "Grasp the cube so that the thumb, middle and ring fingers touch its body."
    rows = agent.base.neighbours(obs, 8)
    proposals = [agent.base.transfer(i, obs) for i in rows]
    f = agent.features(obs, rows, proposals)
    assert f.shape == (len(rows), len(FEATURES)) and len(rows) == 4  # the fixture's 4 Allegro grasps
    assert (f[:, 3:6] > 0).all() and not f[:, 6:].any()  # MiniLM's matches; no LLM read
    best = int(np.argmax(f[:, FEATURES.index("minilm_contacts")]))
    assert np.allclose(agent.act(obs).to_vector(), proposals[best].to_vector())
    assert agent.annotations.of([agent.base.index["grasp_id"][rows[best]]])[0][0] == "body"
    assert agent.stats()["grasps"] == 1
    with pytest.raises(ValueError, match="reader must be one of"):
        make_agent("chosen", checkpoint=save_chooser(model, tmp_path / "bad", {**config, "reader": "gpt"}), cache=False)
    with pytest.raises(FileNotFoundError, match="no model.pt"):
        make_agent("chosen", checkpoint=tmp_path)


@pytest.mark.slow
def test_the_llm_reader_shares_its_prompt_exactly_and_prefers_the_named_part():
    from agents.chooser import LLMReader

    reader = LLMReader()
    texts = ["The thumb and index fingers touch the mug's handle.", "Four fingers grasp the body of the mug."]
    ask = "Pick up the mug with the Allegro Hand, making sure the thumb and index fingers touch the mug's handle."
    shared = reader.log_prob(ask, texts)
    for t, lp in zip(texts, shared):  # each text run alone with its prompt, no cache: the same log-probability
        prompt = reader.tok.encode(f"<|im_start|>user\n{ask}\nDescribe where the hand should touch the object.<|im_end|>\n"
                                   "<|im_start|>assistant\n")
        ids = prompt + reader.tok.encode(t)
        with torch.no_grad():
            logp = torch.log_softmax(reader.model(input_ids=torch.tensor([ids])).logits[0].float(), -1)
        alone = np.mean([float(logp[i - 1, ids[i]]) for i in range(len(prompt), len(ids))])
        assert lp == pytest.approx(alone, abs=1e-3)
    assert shared[0] > shared[1]
    assert (reader.match(ask, [("", "", "")]) == 0).all()  # no text, no match


def test_fit_cross_validates_every_reader_and_writes_the_checkpoint(tmp_path):
    """Hand-made labels and features on the fixture's Allegro grasp ids, through the command line."""
    from mg_env.datasets import load_dataset

    ids = [g.grasp_id for g in load_dataset(FIXTURE).grasps if g.hand == "allegro"]
    assert all(SourceAnnotations(str(FIXTURE)).of(ids))
    rng = np.random.default_rng(0)
    for k in range(60):  # the candidate of highest log-odds holds, and no other: the log-odds feature says which
        logit = rng.normal(size=len(ids))
        mid = k % 2 == 0
        rec = {"id": f"r{k}", "hand": "allegro", "level": "mid" if mid else "high", "logit": logit.tolist(),
               "success": (logit == logit.max()).tolist(), "on_part": [True if mid else None] * len(ids),
               "finger_jaccard": [None if mid else 1.0] * len(ids),
               "cd_cm": rng.uniform(3, 6, len(ids)).tolist(), "pen_cm": [0.0] * len(ids)}
        append_record(tmp_path / "labels.0.jsonl", rec)
        append_record(tmp_path / "chooser_features.0.jsonl", {
            "id": f"r{k}", "object": f"obj{k % 10}", "grasp_ids": [ids[i] for i in rng.permutation(len(ids))],
            "d_text": [0.1] * len(ids), "minilm": rng.normal(size=(len(ids), MATCHES)).tolist(),
            "llm": rng.normal(size=(len(ids), MATCHES)).tolist()})
    out = tmp_path / "chooser"
    args = ["--command", "fit", "--labels", str(tmp_path), "--dataset", str(FIXTURE), "--out", str(out)]
    assert train_chooser(args) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["samples"] == 60 and cfg["objects"] == 10 and cfg["reader"] in ("none", "minilm", "llm", "minilm+llm")
    figs = cfg["val_figures"]
    cv = {r: figs[f"chooser, reader {r} (5-fold CV)"]["success"] for r in ("none", "minilm", "llm", "minilm+llm")}
    assert cv[cfg["reader"]] == max(cv.values()) and cv[cfg["reader"]] > 0.9 > figs["retrieval's first"]["success"]
    assert cfg["weights"]["log_odds"] > 0  # what decides, with its sign
    assert (out / "model.pt").stat().st_size > 0
    (tmp_path / "chooser_features.0.jsonl").write_text("")
    with pytest.raises(UsageError, match="have no features"):
        train_chooser(args)
