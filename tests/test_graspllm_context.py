"""Multi-GraspLLM with a retrieved context (agents/graspllm/context.py, issue 25 item 3), on the `tiny` config.

The fixture dataset has two train objects (cube_6cm, mug_000); Allegro and Panda have grasps on both, so a
request on one object gets its context from the other (the query's own object is never in its context).
"""
import json

import numpy as np
import pytest
import torch

from agents.base import make_agent
from agents.graspllm.config import get_config
from agents.graspllm.context import Context, absolute, conversation_requests, request_key, residual
from agents.graspllm.model import GraspLLM
from agents.graspllm.train import train
from mg_env.datasets import load_dataset
from mg_env.hands import get_hand
from mg_env.objects import load_asset

FIXTURE = "tests/fixtures/synth_dataset"
HANDS = ["allegro", "panda"]  # the fixture's hands with grasps on both of its objects


def obs_of(object_id: str, hand: str, instruction: str = "") -> dict:
    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
            "hand": hand, "object": object_id, "instruction": instruction}


@pytest.fixture(scope="module")
def trained_context(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tiny_context")
    summary = train("tiny", FIXTURE, str(out), HANDS, overrides={"stage1_epochs": 3, "stage2_epochs": 6, "context_k": 2})
    return out, summary


def test_a_correction_round_trips_within_its_window_and_keeps_the_reference_beyond():
    rng = np.random.default_rng(0)
    n, w = 384, 16
    b, ref = rng.integers(0, n, 400), rng.integers(0, n, 400)
    r = residual(b, ref, n, w)
    assert r.min() >= n // 2 - w and r.max() <= n // 2 + w
    near = np.abs(b - ref) <= w  # corrections within the window are exact
    assert near.any() and (~near).any()
    assert np.array_equal(absolute(r, ref, n)[near], b[near])
    assert np.array_equal(absolute(r, ref, n)[~near], ref[~near])  # beyond it: keep the transfer's bin
    assert np.all(residual(ref, ref, n, w) == n // 2)
    out = absolute(rng.integers(0, n, 400), ref, n)  # any tokens decode to valid bins
    assert out.min() >= 0 and out.max() < n


def test_the_context_never_comes_from_the_query_object():
    ctx = Context(FIXTURE, 2)
    for oid in ("cube_6cm", "mug_000"):
        for hand in HANDS:
            o = obs_of(oid, hand, "Grasp it.")
            rows = ctx.retrieval.neighbours(o, 5)
            assert rows and all(ctx.retrieval.index["object"][i] != oid for i in rows)
            vs = ctx.vectors(o)
            assert len(vs) == 2 and all(v.shape == (get_hand(hand).grasp_dim,) for v in vs)
    with pytest.raises(ValueError, match="context_data"):
        Context("", 2)


def test_a_context_model_trains_and_corrects_the_first_retrieved_grasp(trained_context):
    out, summary = trained_context
    log = json.loads((out / "train_log.json").read_text())
    loss = lambda rs: np.mean([r["loss"] for r in rs])
    s1, s2 = [r for r in log if r["stage"] == "stage1"], [r for r in log if r["stage"] == "stage2"]
    assert loss(s2[-5:]) < 0.7 * loss(s1[:3])
    agent = make_agent("graspllm", checkpoint=out)
    m = agent.model
    assert m.cfg.context_k == 2 and m.cfg.context_data == FIXTURE  # the checkpoint names its index
    o = obs_of("mug_000", "allegro", "Grasp the mug.")
    ctx = agent.context.vectors(o)
    # the prompt carries both retrieved grasps as hand + bin tokens
    prompt = m.fmt.grasp_prompt("Grasp the mug.", "allegro", ctx)
    D = get_hand("allegro").grasp_dim
    assert sum(m.vocab.is_bin(t) for t in prompt) == 2 * D
    assert prompt.count(m.vocab.hand("allegro")) == 3  # two in the context, one opening the answer
    tokens, s = m.point_tokens(o["points"], o["scale"])
    for decode in ("ar", "parallel"):
        for t in (0.0, 1.0, 5.0):
            bins = m.decode_bins(tokens, s, "Grasp the mug.", "allegro", decode, t, torch.Generator().manual_seed(1),
                                 context=ctx)
            assert bins.shape == (D,) and bins.min() >= 0 and bins.max() < m.cfg.n_bins
            ref = m.fmt.context_ref("allegro", ctx)  # only corrections within the window are written
            assert np.abs(bins - ref).max() <= m.cfg.context_window
    # with a "no change" correction in every dimension the model proposes the first retrieved grasp, exactly
    ref = m.fmt.context_ref("allegro", ctx)
    kept = absolute(np.full(D, m.cfg.n_bins // 2), ref, m.cfg.n_bins)
    assert np.array_equal(kept, ref) and np.array_equal(m.grasp_of("allegro", kept, ctx), ctx[0])
    moved = kept.copy()
    moved[0] = min(moved[0] + 1, m.cfg.n_bins - 1) if moved[0] < m.cfg.n_bins - 1 else moved[0] - 1
    v = m.grasp_of("allegro", moved, ctx)  # a corrected dimension is its bin's centre, the others the transfer's
    assert v[0] == m.binner.decode("allegro", moved)[0] and np.array_equal(v[1:], ctx[0][1:])
    # candidates each correct a different transfer; decoded as one batch, they are the one-by-one decodings
    props = agent.propose(o, 3)
    assert len(props) == 3 and all(p.hand == "allegro" for p in props)
    windows = [w[:2] for w in (agent.context.vectors(o, 4)[i:] for i in range(3))]
    for decode in ("ar", "parallel"):
        batch = m.decode_candidates(tokens, s, "Grasp the mug.", "allegro", windows, decode)
        single = [m.decode_bins(tokens, s, "Grasp the mug.", "allegro", decode, context=w) for w in windows]
        assert all(np.array_equal(a, b) for a, b in zip(batch, single))
    with pytest.raises(ValueError, match="retrieved grasps per request"):
        m.fmt.grasp_prompt("Grasp the mug.", "allegro")
    with pytest.raises(ValueError, match="retrieved-context model"):
        m.chat(o["points"], o["scale"], ["Grasp the mug."])


def test_training_contexts_come_from_other_objects_and_are_cached(trained_context):
    out, _ = trained_context
    cache = json.loads((out / "context_cache.json").read_text())
    ds = load_dataset(FIXTURE)
    # no cached context is a grasp of the request's own object (a transfer onto its own object is the
    # grasp itself, backed off at most)
    checked = 0
    for conv in ds.conversations:
        for oid, q, hand in conversation_requests(conv):
            if hand not in HANDS or request_key(oid, q, hand) not in cache:
                continue
            vs = [np.asarray(v) for v in cache[request_key(oid, q, hand)]]
            assert all(not any(np.allclose(v, g.vector) for g in ds.grasps if g.object_id == oid and g.hand == hand) for v in vs)
            checked += 1
    assert checked > 0


def test_a_paper_model_refuses_a_context(tmp_path):
    ds = load_dataset(FIXTURE)
    m = GraspLLM(get_config("tiny"), ds.bounds)
    v = np.asarray(ds.grasps[0].vector)
    with pytest.raises(ValueError, match="without a retrieved context"):
        m.fmt.grasp_prompt("Grasp it.", ds.grasps[0].hand, [v, v])
    with pytest.raises(ValueError, match="bin_tokens=true"):
        GraspLLM(get_config("tiny", context_k=2, bin_tokens=False), ds.bounds)


def test_the_changed_share_counts_the_dimensions_a_model_moved():
    from agents.graspllm.collapse import changed_share
    from agents.graspllm.tokens import GraspBinner

    ds = load_dataset(FIXTURE)
    binner = GraspBinner(ds.bounds, 384)
    recs = [{"id": f"s{i}", "hand": g.hand, "grasp": list(g.vector)} for i, g in enumerate(ds.grasps)]
    same = changed_share(recs, recs, binner)
    assert all(st["changed_dims"] == 0 and st["unchanged_grasps"] == 1 for st in same.values())
    def move_x(r):  # the wrist's x five bins toward the middle of its range
        b = binner.encode("allegro", r["grasp"])
        b[0] += 5 if b[0] < 192 else -5
        return dict(r, grasp=[float(binner.decode("allegro", b)[0]), *r["grasp"][1:]])

    moved = [move_x(r) if r["hand"] == "allegro" else r for r in recs]
    st = changed_share(moved, recs, binner)
    D = get_hand("allegro").grasp_dim
    assert st["allegro"]["changed_dims"] == pytest.approx(1 / D) and st["allegro"]["unchanged_grasps"] == 0
    assert st["panda"]["changed_dims"] == 0


def test_a_checkpoint_may_leave_out_the_frozen_encoder_its_config_names(trained_context, tmp_path):
    import shutil

    out, _ = trained_context
    ck = tmp_path / "ck"
    shutil.copytree(out, ck, ignore=shutil.ignore_patterns("state.pt", "encoder_cache.pt"))
    shutil.move(str(ck / "encoder"), str(tmp_path / "enc"))
    meta = json.loads((ck / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="no encoder"):
        GraspLLM.load(ck)
    meta["config"]["encoder"] = str(tmp_path / "enc")
    (ck / "config.json").write_text(json.dumps(meta))
    a, b = GraspLLM.load(out), GraspLLM.load(ck)
    o = obs_of("cube_6cm", "panda")
    ctx = make_agent("graspllm", checkpoint=out).context.vectors(o)
    va = a.grasp_vector(o["points"], o["scale"], "Grasp it.", "panda", context=ctx)
    vb = b.grasp_vector(o["points"], o["scale"], "Grasp it.", "panda", context=ctx)
    assert np.array_equal(va, vb)
