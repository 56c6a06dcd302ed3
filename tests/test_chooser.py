"""The `chosen` agent: a chooser among retrieval's transfers that reads the request, and its trainer."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.base import make_agent
from agents.chooser import (MATCHES, READERS, Chooser, SourceAnnotations, candidate_features, features_of, prefix_tree,
                            read_request, save_chooser, tree_mask)
from agents.evaluate import append_record
from agents.train_chooser import CD_WEIGHTS, choices, labelled_records, main as train_chooser, pick, tensors, train, utility
from mg_env.cli import UsageError

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # the fixture predates recorded object geometry


def part_requests(n: int, seed: int, k: int = 8) -> list[dict]:
    """Mid-level requests in which exactly the candidates whose source part matches best (MiniLM's part match)
    touch the named part; every candidate holds, and the log-odds, text distance and other matches are noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = {f: rng.normal(size=k) for f in MATCHES}
        out.append({"id": f"r{i}", "hand": "allegro", "logit": rng.normal(size=k).tolist(), "d_text": rng.uniform(0, .3, k).tolist(),
                    **{f: v.tolist() for f, v in m.items()}, "success": [True] * k,
                    "on_part": (m["minilm_part"] == m["minilm_part"].max()).tolist(), "finger_jaccard": [None] * k,
                    "cd_cm": rng.uniform(3, 6, k).tolist()})
    return out


def test_the_chooser_learns_to_follow_the_reader_and_cannot_without_one():
    fit_on, held = part_requests(400, 0), part_requests(200, 1)
    hit = lambda reader: np.mean([r["on_part"][j] for r, j in zip(held, choices(train(tensors(fit_on, reader)),  # noqa: E731
                                                                                      tensors(held, reader)))])
    assert hit("minilm") > 0.95  # held-out requests
    assert hit("none") < 0.3 and hit("llm") < 0.3  # chance is 1/8: nothing but MiniLM's part match tells them apart


def test_the_target_is_held_plus_the_intention_that_the_request_names():
    low = {"success": [True, False], "on_part": [None, None], "finger_jaccard": [None, None]}
    mid = {"success": [True, True], "on_part": [False, True], "finger_jaccard": [None, None]}
    high = {"success": [False, True], "on_part": [None, None], "finger_jaccard": [1.0, 0.5]}
    assert utility(low).tolist() == [1, 0] and utility(mid).tolist() == [1, 2] and utility(high).tolist() == [1, 1.5]
    tie = {**mid, "on_part": [True, True], "cd_cm": [5.0, 3.0]}
    assert utility(tie).tolist() == [2, 2] and utility(tie, 0.1).tolist() == pytest.approx([1.5, 1.7])  # CD breaks it
    f = candidate_features([20.0, -1.0], [0.0, 0.1], {"llm_contacts": np.array([-1.0, -2.0])},
                           ("log_odds", "place", "text_distance", "llm_contacts"))
    assert np.allclose(f, [[10, 0, 0, -1], [-1, 1, 0.1, -2]])  # clipped log-odds, the place, ...
    with pytest.raises(ValueError, match="no matches read"):
        candidate_features([0.0], [0.0], {}, features_of("minilm"))
    with pytest.raises(ValueError, match="unknown features"):
        Chooser(("log_odds", "gpt_part"))


def test_texts_run_as_one_tree_of_shared_prefixes_each_node_seeing_only_its_ancestors():
    tokens, parent, paths = prefix_tree([[5, 6, 7], [5, 6, 8], [5], [9, 6]])
    assert tokens == [5, 6, 7, 8, 9, 6] and parent == [-1, 0, 1, 1, -1, 4]  # 6 nodes for 9 tokens; [5] is a node of [5, 6, 7]
    assert paths == [[0, 1, 2], [0, 1, 3], [0], [4, 5]]
    mask, positions = tree_mask(parent, prompt_len=2)
    seen = (mask[0, 0] == 0).int()
    assert seen[:, :2].all()  # every node sees the prompt
    assert seen[3, 2:].tolist() == [1, 1, 0, 1, 0, 0]  # 8 sees 5, 6 and itself, not its sibling 7 nor the other text
    assert seen[5, 2:].tolist() == [0, 0, 0, 0, 1, 1]
    assert positions.tolist() == [[2, 3, 4, 4, 2, 3]]  # each token at the place its own text puts it


def test_the_rule_keeps_the_intention_and_cd_and_breaks_near_ties_by_what_is_read():
    first = {"success": 0.8, "on_part": 0.85, "finger_jaccard": 0.66, "cd_cm": 4.5}
    m = lambda suc, part=0.9, cd=4.4: {"success": suc, "on_part": part, "finger_jaccard": 0.7, "cd_cm": cd}  # noqa: E731
    cv = {("none", 0.0): m(0.95, part=0.8), ("minilm", 0.0): m(0.90), ("minilm+llm", 0.0): m(0.903),
          ("minilm+llm", 0.1): m(0.93, cd=4.6)}
    assert pick(cv, first) == ("minilm", 0.0)  # none loses part hit, 0.1 CD; 0.903 ties 0.90, MiniLM reads less
    assert pick({("minilm", 0.1): m(0.91), ("minilm", 0.0): m(0.908)}, first) == ("minilm", 0.0)
    assert pick({("none", 0.0): m(0.95, part=0.8)}, first) is None


def test_the_agent_returns_the_candidate_its_chooser_scores_highest(tmp_path, observe):
    feats = features_of("minilm")
    model = Chooser(feats)
    with torch.no_grad():  # only the reader's contact-text match counts
        model.linear.weight.zero_()
        model.linear.weight[0, feats.index("minilm_contacts")] = 1.0
    config = {"reader": "minilm", "features": list(feats), "ranker": "agents/checkpoints/ranker_v4",
              "dataset": str(FIXTURE), "n_candidates": 8}
    save_chooser(model, tmp_path / "c", config)
    agent = make_agent("chosen", checkpoint=tmp_path / "c", cache=False)
    obs = observe("allegro", "cube_6cm")
    obs["instruction"] = "Grasp the cube so that the thumb, middle and ring fingers touch its body."
    rows = agent.base.neighbours(obs, 8)
    proposals = [agent.base.transfer(i, obs) for i in rows]
    f = agent.features(obs, rows, proposals)
    assert f.shape == (len(rows), len(feats)) and len(rows) == 4  # the fixture's 4 Allegro grasps
    assert (f[:, 3:6] > 0).all() and set(agent.readers) == {"minilm"}  # MiniLM's matches; no LLM loaded
    best = int(np.argmax(f[:, feats.index("minilm_contacts")]))
    assert np.allclose(agent.act(obs).to_vector(), proposals[best].to_vector())
    assert agent.annotations.of([agent.base.index["grasp_id"][rows[best]]])[0][0] == "body"
    assert agent.stats()["grasps"] == 1
    _, part_only = read_request(agent.readers, agent.annotations, agent.base, obs, rows, ("minilm_part",))
    assert set(part_only) == {"minilm_part"} and np.allclose(part_only["minilm_part"], f[:, feats.index("minilm_part")])
    bad = {k: v for k, v in config.items() if k != "features"}
    with pytest.raises(ValueError, match="names no 'features'"):
        make_agent("chosen", checkpoint=save_chooser(model, tmp_path / "bad", bad), cache=False)
    with pytest.raises(FileNotFoundError, match="no model.pt"):
        make_agent("chosen", checkpoint=tmp_path)


@pytest.mark.slow
def test_the_llm_reader_shares_its_prompt_exactly_and_prefers_the_named_part():
    from agents.chooser import LLMReader

    reader = LLMReader()
    texts = ["The thumb and index fingers touch the mug's handle.", "Four fingers grasp the body of the mug.", "handle",
             "The thumb and index fingers touch the mug's body.", "The thumb"]  # shared prefixes; one text a prefix of another
    ask = "Pick up the mug with the Allegro Hand, making sure the thumb and index fingers touch the mug's handle."
    shared = reader.log_prob(ask, texts)
    for t, lp in zip(texts, shared):  # each text run alone with its prompt, no cache: the same log-probability
        prompt = reader.tok.encode(f"<|im_start|>user\n{ask}\nDescribe where the hand should touch the object.<|im_end|>\n"
                                   "<|im_start|>assistant\n")
        ids = prompt + reader.tok.encode(t)
        with torch.no_grad():
            logp = torch.log_softmax(reader.model(input_ids=torch.tensor([ids])).logits[0].float(), -1)
        alone = np.mean([float(logp[i - 1, ids[i]]) for i in range(len(prompt), len(ids))])
        assert lp == pytest.approx(alone, abs=1e-4)
    assert len(prefix_tree([reader.tok.encode(t) for t in texts])[0]) < sum(len(reader.tok.encode(t)) for t in texts)
    assert shared[0] > shared[1]
    assert (reader.match(ask, ["", ""]) == 0).all()  # no text, no match


def write_labels(folder: Path, ids: list[str], n: int, seed: int) -> None:
    """n hand-made labelled requests with features on the grasp ids `ids`: the candidate of highest log-odds holds,
    and no other, nearest the request's grasp: the log-odds feature says which."""
    rng = np.random.default_rng(seed)
    folder.mkdir(exist_ok=True)
    for k in range(n):
        logit = rng.normal(size=len(ids))
        mid = k % 2 == 0
        rec = {"id": f"r{k}", "hand": "allegro", "level": "mid" if mid else "high", "logit": logit.tolist(),
               "success": (logit == logit.max()).tolist(), "on_part": [True if mid else None] * len(ids),
               "finger_jaccard": [None if mid else 1.0] * len(ids),
               "cd_cm": np.where(logit == logit.max(), 3.0, rng.uniform(4, 6, len(ids))).tolist(), "pen_cm": [0.0] * len(ids)}
        append_record(folder / "labels.0.jsonl", rec)
        append_record(folder / "chooser_features.0.jsonl", {
            "id": f"r{k}", "object": f"obj{k % 10}", "grasp_ids": [ids[i] for i in rng.permutation(len(ids))],
            "d_text": [0.1] * len(ids), **{f: rng.normal(size=len(ids)).tolist() for f in MATCHES}})


def test_fit_cross_validates_every_reader_and_writes_the_checkpoint(tmp_path):
    """Hand-made labels and features on the fixture's Allegro grasp ids, through the command line."""
    from mg_env.datasets import load_dataset

    ids = [g.grasp_id for g in load_dataset(FIXTURE).grasps if g.hand == "allegro"]
    assert all(SourceAnnotations(str(FIXTURE)).of(ids))
    write_labels(tmp_path, ids, 60, seed=0)
    out = tmp_path / "chooser"
    args = ["--command", "fit", "--labels", str(tmp_path), "--dataset", str(FIXTURE), "--out", str(out)]
    assert train_chooser(args) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["samples"] == 60 and cfg["objects"] == 10 and cfg["reader"] in READERS
    assert cfg["features"] == list(features_of(cfg["reader"])) and cfg["cd_weight"] in CD_WEIGHTS
    figs = cfg["val_figures"]
    cv = {(r, w): figs[f"chooser, reader {r}, CD weight {w} (5-fold CV)"]["success"] for r in READERS for w in CD_WEIGHTS}
    kept = cv[cfg["reader"], cfg["cd_weight"]]
    assert kept >= max(cv.values()) - 0.005 and kept > 0.9 > figs["retrieval's first"]["success"]
    assert cfg["weights"]["log_odds"] > 0  # what decides, with its sign
    assert (out / "model.pt").stat().st_size > 0
    (tmp_path / "chooser_features.0.jsonl").write_text("")
    with pytest.raises(UsageError, match="have no features"):
        train_chooser(args)


def test_fit_on_train_requests_is_chosen_on_val_requests_that_no_fit_sees(tmp_path):
    from mg_env.datasets import load_dataset

    ids = [g.grasp_id for g in load_dataset(FIXTURE).grasps if g.hand == "allegro"]
    write_labels(tmp_path / "train", ids, 60, seed=0)
    write_labels(tmp_path / "val", ids, 30, seed=1)
    out = tmp_path / "chooser"
    assert train_chooser(["--command", "fit", "--labels", str(tmp_path / "train"), "--val-labels", str(tmp_path / "val"),
                          "--dataset", str(FIXTURE), "--out", str(out)]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["samples"] == 60 and cfg["val_samples"] == 30 and cfg["recipe"]["folds"] is None
    figs = cfg["val_figures"]
    held = {(r, w): figs[f"chooser, reader {r}, CD weight {w} (fitted on train)"]["success"] for r in READERS for w in CD_WEIGHTS}
    assert held[cfg["reader"], cfg["cd_weight"]] > 0.9 > figs["retrieval's first"]["success"]  # val's own first
    # the kept weights are the train fit's: refitting on train gives them again
    again = train(tensors(labelled_records(tmp_path / "train"), cfg["reader"], cfg["cd_weight"]))
    assert again.weights() == pytest.approx(cfg["weights"], rel=1e-4)
