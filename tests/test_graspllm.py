"""Multi-GraspLLM (agents/graspllm): tokenisation, constrained decoding, training, checkpoints.

Everything runs on the `tiny` config (a 2-layer LlamaConfig model with a byte tokenizer, a 1-block
point encoder): no download, seconds on a CPU.
"""
import json

import numpy as np
import pytest
import torch

from agents.base import make_agent
from agents.graspllm.config import get_config
from agents.graspllm.data import IGNORE, POINT_SLOT, collate, encode_objects
from agents.graspllm.encoder import EncoderConfig, PointEncoder, farthest_point_sample
from agents.graspllm.model import GraspLLM
from agents.graspllm.tokens import GraspBinner
from agents.graspllm.train import build_sets, train
from mg_env.datasets import load_dataset
from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.objects import load_asset

FIXTURE = "tests/fixtures/synth_dataset"
HANDS = ["allegro", "shadow", "panda"]


@pytest.fixture(scope="module")
def ds():
    return load_dataset(FIXTURE)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, ds):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tiny")
    summary = train("tiny", FIXTURE, str(out), overrides={"stage1_epochs": 3, "stage2_epochs": 6})
    return out, summary


def obs_of(object_id: str, hand: str, instruction: str = "") -> dict:
    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
            "hand": hand, "object": object_id, "instruction": instruction}


@pytest.mark.parametrize("n_bins", [256, 384, 512])
def test_round_trip_within_half_a_bin(ds, n_bins):
    binner = GraspBinner(ds.bounds, n_bins)
    rng = np.random.default_rng(0)
    for hand in HANDS:
        lo, hi = binner.bounds[hand]
        W = binner.width(hand)
        V = lo + rng.uniform(0, 1, (200, len(lo))) * (hi - lo)
        V = np.vstack([V, lo, hi, [g.vector for g in ds.select(hand, "train")]])  # the edges and the real grasps
        for v in V:
            b = binner.encode(hand, v)
            assert b.shape == (get_hand(hand).grasp_dim,) and b.min() >= 0 and b.max() < n_bins
            assert np.all(np.abs(binner.decode(hand, b) - v) <= W / 2 * (1 + 1e-9))
        # outside the bounds: clipped to the end bins, never an invalid bin
        far = binner.encode(hand, hi + 10.0)
        assert np.all(far == n_bins - 1) and np.all(binner.encode(hand, lo - 10.0) == 0)
    with pytest.raises(ValueError, match="allegro"):
        binner.encode("allegro", np.zeros(7))
    with pytest.raises(ValueError, match=r"\[0, 255\]|\[0, 383\]|\[0, 511\]"):
        binner.decode("panda", np.full(7, n_bins))


@pytest.fixture(scope="module")
def untrained(ds):
    return GraspLLM(get_config("tiny"), ds.bounds)


@pytest.mark.parametrize("decode", ["ar", "parallel"])
def test_constrained_decoding_always_valid(untrained, decode):
    """Even an untrained model (the worst case) yields exactly D in-range bins -> a valid Grasp for each hand."""
    obs = obs_of("cube_6cm", "allegro")
    tokens, s = untrained.point_tokens(obs["points"], obs["scale"])
    gen = torch.Generator().manual_seed(0)
    for hand in HANDS:
        for temp in (0.0, 1.0, 5.0):
            for _ in range(3):
                b = untrained.decode_bins(tokens, s, "Grasp it.", hand, decode, temperature=temp, generator=gen)
                assert b.dtype == np.int64 and b.shape == (get_hand(hand).grasp_dim,)
                assert b.min() >= 0 and b.max() < untrained.cfg.n_bins
                v = untrained.binner.decode(hand, b)
                lo, hi = untrained.binner.bounds[hand]
                assert np.all(v >= lo) and np.all(v <= hi)
                Grasp.from_vector(hand, v).validated()
    with pytest.raises(ValueError, match="decode"):
        untrained.decode_bins(tokens, s, "x", "panda", "beam")


def test_ar_decoder_with_cache_matches_full_forward(untrained):
    """The KV-cached greedy decoder picks, at each step, the argmax over bins of a full forward pass."""
    m = untrained
    obs = obs_of("cube_6cm", "shadow")
    tokens, s = m.point_tokens(obs["points"], obs["scale"])
    bins = m.decode_bins(tokens, s, "Grasp it.", "shadow", "ar")
    ids = m.fmt.grasp_prompt("Grasp it.", "shadow") + [m.vocab.bin(b) for b in bins]
    with torch.no_grad():
        h, _ = m.hidden(m.embed(torch.tensor([ids]), tokens, s))
        P = len(ids) - len(bins)
        full = m.bin_logits(h[0, P - 1:-1]).argmax(-1).numpy()
    assert np.array_equal(full, bins)


def test_sequences_carry_the_exact_grasps(ds, untrained):
    sets = build_sets(untrained, ds, None)
    vec = {g.grasp_id: g for g in ds.grasps}
    convs = {c.id: c for c in ds.conversations}
    assert len(sets["stage1"]) == sum(c.type == "single" for c in ds.conversations)
    assert len(sets["stage2"]) == len(ds.conversations)  # the fixture's objects are all train-split
    seq = sets["stage2"][0]
    conv = convs[ds.conversations[0].id]
    assert seq.ids.count(POINT_SLOT) == untrained.encoder.cfg.n_groups
    assert len(seq.grasps) == len(conv.grasp_ids)
    for (pos, hand, bins), gid in zip(seq.grasps, conv.grasp_ids):
        g = vec[gid]
        assert hand == g.hand and seq.ids[pos] == untrained.vocab.hand(hand)
        assert np.array_equal(bins, untrained.binner.encode(hand, g.vector))
        assert seq.ids[pos + 1:pos + 1 + len(bins)] == [untrained.vocab.bin(b) for b in bins]
        assert all(seq.labels[pos + 1 + k] == seq.ids[pos + 1 + k] for k in range(len(bins)))
    assert all(seq.labels[i] == IGNORE for i, t in enumerate(seq.ids) if t == POINT_SLOT)
    cache = encode_objects(untrained.encoder, {s.object_id for s in sets["stage2"][:4]})
    batch = collate(sets["stage2"][:4], cache)
    loss, stats = untrained.loss(batch)
    assert torch.isfinite(loss) and stats["par_n"] > 0


def test_flags_drop_the_hand_and_scale_tokens(ds):
    m = GraspLLM(get_config("tiny", hand_token=False, scale_token=False), ds.bounds)
    seq = build_sets(m, ds, None)["stage2"][0]
    assert m.vocab.scale not in seq.ids and not any(m.vocab.hand(h) in seq.ids for h in HANDS)
    obs = obs_of("cube_6cm", "panda")
    tokens, s = m.point_tokens(obs["points"], obs["scale"])
    assert m.decode_bins(tokens, s, "Grasp it.", "panda", "ar").shape == (7,)


def test_plain_text_bins_flag_writes_decimal_numbers_and_decodes_valid_grasps(ds):
    """bin_tokens=False (the paper's "w/o grasp bin token"): the bins are decimal text in the base
    vocabulary, and the constrained decoder still spells exactly D numbers in [0, n_bins)."""
    m = GraspLLM(get_config("tiny", bin_tokens=False), ds.bounds)
    assert len(m.vocab) == len(HANDS) + 1  # hand tokens + <scale>, no bin tokens
    seq = build_sets(m, ds, None)["stage1"][0]
    pos, hand, bins = seq.grasps[0]
    text = m.tok.decode(seq.ids[pos + 1:pos + 1 + 200])
    assert text.startswith(" ".join(map(str, bins)))
    assert all(seq.labels[pos + 1 + k] == seq.ids[pos + 1 + k] for k in range(len(bins)))
    obs = obs_of("cube_6cm", "allegro")
    tokens, s = m.point_tokens(obs["points"], obs["scale"])
    gen = torch.Generator().manual_seed(0)
    for hand in HANDS:
        for temp in (0.0, 1.0, 5.0):
            b = m.decode_bins(tokens, s, "Grasp it.", hand, "ar", temperature=temp, generator=gen)
            assert b.shape == (get_hand(hand).grasp_dim,) and b.min() >= 0 and b.max() < m.cfg.n_bins
            Grasp.from_vector(hand, m.binner.decode(hand, b)).validated()


def test_tiny_config_trains_and_loss_falls(trained):
    out, summary = trained
    log = json.loads((out / "train_log.json").read_text())
    s1 = [r["loss"] for r in log if r["stage"] == "stage1"]
    s2 = [r["loss"] for r in log if r["stage"] == "stage2"]
    assert len(s1) >= 6 and len(s2) >= 20
    assert np.mean(s1[-3:]) < 0.9 * np.mean(s1[:3])
    assert np.mean(s2[-5:]) < np.mean(s2[:5])
    assert np.mean(s2[-5:]) < 0.7 * np.mean(s1[:3])
    assert summary["stage2"]["tokens"] > 0 and (out / "curves.png").stat().st_size > 1000


def test_training_resumes_from_its_state(trained):
    out, summary = trained
    again = train("tiny", FIXTURE, str(out), overrides={"stage1_epochs": 3, "stage2_epochs": 6})
    assert again["stage2"]["step"] == summary["stage2"]["step"]  # finished stages are not re-run


def test_checkpoint_reloads_to_the_same_outputs(trained):
    out, _ = trained
    a, b = make_agent("graspllm", checkpoint=out), make_agent("graspllm", checkpoint=out, decode="parallel")
    c = make_agent("graspllm", checkpoint=out)
    for hand in HANDS:
        o = obs_of("mug_000" if hand != "panda" else "cube_6cm", hand, "Grasp the mug.")
        assert np.array_equal(a.act(o).to_vector(), c.act(o).to_vector())
        assert b.act(o).to_vector().shape == (get_hand(hand).grasp_dim,)
    with torch.no_grad():  # bit-identical weights of the trained parts
        for k, v in a.model.trainable_state().items():
            assert torch.equal(v, c.model.trainable_state()[k]), k
    assert a.model.has_lora and any("lora_" in k for k in a.model.trainable_state())


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_agent("graspllm", checkpoint=tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no Multi-GraspLLM checkpoint"):
        make_agent("graspllm", checkpoint=tmp_path)
    with pytest.raises(FileNotFoundError, match="pretrained point encoder"):
        GraspLLM(get_config("tiny", encoder=str(tmp_path)), {})


def test_point_encoder_shapes_and_fps():
    torch.manual_seed(0)
    cfg = EncoderConfig(n_points=256, n_groups=16, group_size=16, width=32, depth=1, heads=2)
    enc = PointEncoder(cfg).eval()
    x = torch.randn(2, 300, 3)
    t = enc(enc.prepare(x))
    assert t.shape == (2, 16, 32)
    idx = farthest_point_sample(x[:, :256], 16)
    assert idx.shape == (2, 16) and all(len(set(r.tolist())) == 16 for r in idx)
    with pytest.raises(ValueError, match="256"):
        enc.prepare(torch.randn(1, 100, 3))


def test_chat_constrains_every_grasp_it_writes(ds):
    """A chat answer that emits a hand token continues with exactly that hand's bins (here the hand
    token's output row is made to win, so the first thing written is a Panda grasp)."""
    m = GraspLLM(get_config("tiny"), ds.bounds)
    o = obs_of("cube_6cm", "panda")
    tokens, s = m.point_tokens(o["points"], o["scale"])
    with torch.no_grad():
        h, _ = m.hidden(m.embed(torch.tensor([m.fmt.user_turn("Grasp it.", True)]), tokens, s))
        m.new_emb.weight[m.vocab.hand("panda") - m.vocab.base_vocab] = 10 * h[0, -1]
    text, grasps = m.chat(o["points"], o["scale"], ["Grasp it."], max_new=3)
    assert text.startswith("<hand:panda> <grasp>") and grasps and grasps[0][0] == "panda"
    for hand, v in grasps:
        assert v.shape == (get_hand(hand).grasp_dim,)
        Grasp.from_vector(hand, v).validated()
    # a history in the dataset's text form encodes to the ids training used for the same answer
    conv = next(c for c in ds.conversations if c.type == "cross_hand")
    seq = m.fmt.conversation(conv, {g.grasp_id: (g.hand, g.vector) for g in ds.grasps}, 10_000)
    u = m.fmt.user_turn(conv.conversations[0]["value"], True)
    a = m.fmt.answer_ids(conv.conversations[1]["value"])
    assert seq.ids[:len(u) + len(a)] == u + a
    with pytest.raises(ValueError, match="alternate"):
        m.chat(o["points"], o["scale"], ["a", "b"])


@pytest.mark.slow
def test_ablations_train_each_flag_with_one_budget_and_score_it(tmp_path):
    """agents.graspllm.ablate: each variant = the recipe + one flag, the same step caps, scored by agents.evaluate."""
    from agents.graspllm.ablate import main as ablate

    assert ablate(["--config", "tiny", "--data", FIXTURE, "--out", str(tmp_path), "--variants", "full", "no_bin_tokens",
                   "--stage1-steps", "2", "--stage2-steps", "3", "--limit", "1", "--split", "train", "--jobs", "1"]) == 0
    rows = json.loads((tmp_path / "ablations.json").read_text())
    assert [r["name"] for r in rows] == ["full", "no_bin_tokens"]
    for r in rows:
        assert r["train"]["stage1"]["step"] == 2 and r["train"]["stage2"]["step"] == 3
        assert r["test"]["n"] == 3  # one sample per hand, judged in physics
    cfg = json.loads((tmp_path / "no_bin_tokens" / "config.json").read_text())["config"]
    assert cfg["bin_tokens"] is False and cfg["stage2_max_steps"] == 3
    md = (tmp_path / "ablations.md").read_text()
    assert "| no_bin_tokens | bin_tokens=false |" in md and "n/a (text)" in md
