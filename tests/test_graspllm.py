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


def test_the_llm_scores_given_grasps_and_its_own_one_pass_grasp_scores_highest(untrained):
    """log_likelihood: the mean log-probability of each given grasp's bins under the one-pass head; the head's own
    greedy grasp (every dimension its argmax bin) scores at least as high as any other, a far one lower."""
    obs = obs_of("cube_6cm", "allegro", "Grasp the cube.")
    agent = make_agent("graspllm", model=untrained, decode="parallel")
    own = agent.act(obs)
    others = [Grasp.from_vector("allegro", untrained.binner.decode("allegro", np.full(22, b))) for b in (0, untrained.cfg.n_bins // 2, untrained.cfg.n_bins - 1)]
    ll = agent.log_likelihood(obs, [own] + others)
    assert ll.shape == (4,) and np.isfinite(ll).all() and ll[0] >= ll[1:].max() and ll[0] <= 0
    assert agent.log_likelihood(obs, [own])[0] == pytest.approx(ll[0], abs=1e-5)  # one batch, no cross-talk
    with pytest.raises(ValueError, match="observed hand"):
        agent.log_likelihood(obs, [Grasp.from_vector("panda", np.zeros(7))])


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


# --- contact tokens (issue 25 item 1) ----------------------------------------------------------------
from agents.graspllm.data import NO_CONTACT, contact_targets, dataset_contacts, object_clouds  # noqa: E402
from agents.graspllm.tokens import hand_fingers  # noqa: E402

TINY_CONTACTS = {"contact_tokens": True}


@pytest.fixture(scope="module")
def untrained_contacts(ds):
    return GraspLLM(get_config("tiny", **TINY_CONTACTS), ds.bounds)


def grasp_tail(m, question: str, hand: str, entries: list[int], bins) -> tuple[list[int], int]:
    """The ids a contact-token model decodes for one grasp (prompt + contact block + bins), and the prompt's length."""
    prompt = m.fmt.grasp_prompt(question, hand)
    return prompt + m.fmt.contact_ids(hand, entries) + [m.vocab.bin(b) for b in bins], len(prompt)


@pytest.mark.parametrize("decode", ["ar", "parallel"])
def test_contact_decoder_writes_one_entry_per_finger_then_d_bins(untrained_contacts, decode):
    """Every hand, temperatures 0 / 1 / 5, even untrained: exactly one valid entry per finger of the hand
    (a point-token index or none), then exactly D in-range bins; the sequence is the training layout."""
    m = untrained_contacts
    G = m.encoder.cfg.n_groups
    obs = obs_of("cube_6cm", "allegro")
    tokens, s = m.point_tokens(obs["points"], obs["scale"])
    gen = torch.Generator().manual_seed(0)
    seen = set()
    for hand in HANDS:
        fingers = hand_fingers(hand)
        for temp in (0.0, 1.0, 5.0):
            for _ in range(3):
                entries, b = m.decode_grasp(tokens, s, "Grasp it.", hand, decode, temperature=temp, generator=gen)
                assert len(entries) == len(fingers) and all(NO_CONTACT <= e < G for e in entries)
                assert b.dtype == np.int64 and b.shape == (get_hand(hand).grasp_dim,)
                assert b.min() >= 0 and b.max() < m.cfg.n_bins
                Grasp.from_vector(hand, m.binner.decode(hand, b)).validated()
                ids, P = grasp_tail(m, "Grasp it.", hand, entries, b)
                block = ids[P:P + 2 * len(fingers)]
                assert block[0::2] == [m.vocab.finger(f) for f in fingers]  # each finger once, in HandSpec order
                assert all(m.vocab.is_contact(t) for t in block[1::2])
                seen.update(entries)
    assert len(seen) > 3  # sampling reaches several entries, not one fixed answer


def test_contact_decoder_with_cache_matches_full_forward(untrained_contacts):
    """Greedy decoding with the KV cache picks, at each entry and each bin, the argmax over the contact
    tokens / bin tokens of one full forward pass of the decoded sequence."""
    m = untrained_contacts
    obs = obs_of("cube_6cm", "shadow")
    tokens, s = m.point_tokens(obs["points"], obs["scale"])
    entries, bins = m.decode_grasp(tokens, s, "Grasp it.", "shadow", "ar")
    ids, P = grasp_tail(m, "Grasp it.", "shadow", entries, bins)
    K = len(entries)
    with torch.no_grad():
        h, _ = m.hidden(m.embed(torch.tensor([ids]), tokens, s))
    at_fingers = h[0, P:P + 2 * K:2]  # the hidden state at each <finger:f> predicts its entry
    assert (m.contact_logits(at_fingers, tokens.expand(K, -1, -1)).argmax(-1) - 1).tolist() == entries
    assert np.array_equal(m.bin_logits(h[0, P + 2 * K - 1:-1]).argmax(-1).numpy(), bins)
    # the one-pass head reads the last entry's state
    par = m.decode_bins(tokens, s, "Grasp it.", "shadow", "parallel")
    assert np.array_equal(par, m.parallel_logits(h[0, P + 2 * K - 1][None], "shadow")[0].argmax(-1).numpy())


def test_steering_by_given_contacts_is_obeyed(untrained_contacts):
    """Given entries are written as given (an index, "none", or an object-frame point -> its nearest
    token), at every temperature; the other fingers are the model's; bad steering is a clear error."""
    m = untrained_contacts
    G = m.encoder.cfg.n_groups
    obs = obs_of("cube_6cm", "allegro")
    cloud = m.object_cloud(obs["points"], obs["scale"])
    gen = torch.Generator().manual_seed(1)
    rng = np.random.default_rng(0)
    agent = make_agent("graspllm", model=m, temperature=1.0)
    for hand in HANDS:
        fingers = hand_fingers(hand)
        free = m.grasp_with_contacts(obs["points"], obs["scale"], "Grasp it.", hand)[1]
        for temp in (0.0, 1.0, 5.0):
            for trial in range(4):
                chosen = rng.choice(fingers, size=rng.integers(1, len(fingers) + 1), replace=False)
                want = {str(f): (int(rng.integers(G)) if trial % 2 else "none") for f in chosen}
                got = m.grasp_with_contacts(obs["points"], obs["scale"], "Grasp it.", hand, contacts=want,
                                            temperature=temp, generator=gen)[1]
                assert set(got) == set(fingers)
                for f, c in want.items():
                    assert got[f] == (None if c == "none" else c)
        target = cloud.centres[5] + 0.002  # a point 3.5 mm off token 5's centre
        o = obs_of("cube_6cm", hand)
        g = agent.act(o, contacts={fingers[0]: target.tolist()})
        assert agent.last_contacts[fingers[0]] == cloud.nearest_centre(target) == 5
        assert g.to_vector().shape == (get_hand(hand).grasp_dim,)
        regions = agent.contact_regions(o)
        assert set(regions) == {f for f, c in agent.last_contacts.items() if c is not None}
        assert all(r.shape == (m.encoder.cfg.group_size, 3) for r in regions.values())
        # greedy, unsteered fingers keep the model's choice when another finger's entry is given after them
        last = fingers[-1]
        steered = m.grasp_with_contacts(obs["points"], obs["scale"], "Grasp it.", hand, contacts={last: "none"})[1]
        assert all(steered[f] == free[f] for f in fingers[:-1]) and steered[last] is None
    pts, sc = obs["points"], obs["scale"]
    with pytest.raises(ValueError, match="not a finger of the panda.*left"):
        m.grasp_with_contacts(pts, sc, "x", "panda", contacts={"thumb": 1})
    with pytest.raises(ValueError, match=r"point-token index in \[0, 15\]"):
        m.grasp_with_contacts(pts, sc, "x", "allegro", contacts={"thumb": G})
    with pytest.raises(ValueError, match="contacts\\['thumb'\\]"):
        m.grasp_with_contacts(pts, sc, "x", "allegro", contacts={"thumb": "tip"})
    with pytest.raises(ValueError, match="no contact tokens"):
        GraspLLM(get_config("tiny"), m.binner.to_dict()["bounds"]).grasp_with_contacts(pts, sc, "x", "allegro",
                                                                                       contacts={"thumb": 1})


def test_contact_targets_follow_the_dataset_contacts_of_the_closed_hand(ds, untrained_contacts):
    """Targets: "none" exactly for the fingers the row does not list as touching; a touching finger's entry
    is a token near the closed hand's finger; sequences carry the block, fingers unlabelled, entries labelled."""
    m = untrained_contacts
    targets = dataset_contacts(m.encoder, ds, [g.grasp_id for g in ds.grasps])
    clouds = object_clouds(m.encoder, {g.object_id for g in ds.grasps})
    n_touch = 0
    for g in ds.grasps:
        t = targets[g.grasp_id]
        spec = get_hand(g.hand)
        closed = Grasp.from_vector(g.hand, g.closed_grasp)
        poses = spec.link_poses(closed.to_matrix(), closed.joints)
        from mg_env.hands.surface import hand_points
        hp = hand_points(spec)
        surface, names = hp.posed(poses), np.asarray(hp.link_names)[hp.link_index]
        for f, c in zip(spec.fingers, t):
            assert (c == NO_CONTACT) == (f not in g.contact_fingers), (g.grasp_id, f)
            if c != NO_CONTACT:
                n_touch += 1
                d = np.linalg.norm(surface[np.isin(names, spec.fingers[f])][:, None] - clouds[g.object_id].centres[c], axis=-1)
                assert d.min() < 0.03, (g.grasp_id, f, d.min())  # within a group's reach of the finger (16 groups, 6 cm objects)
        # the geometric rule (no dataset row) on the same closed hand agrees on who touches for most fingers
        geo = contact_targets(g.hand, g.closed_grasp, clouds[g.object_id])
        assert sum((a == NO_CONTACT) == (b == NO_CONTACT) for a, b in zip(geo, t)) >= len(t) - 2
    assert n_touch >= len(ds.grasps)
    seq = build_sets(m, ds, None)["stage1"][0]
    pos, hand, bins = seq.grasps[0]
    K = len(hand_fingers(hand))
    block = seq.ids[pos - 2 * K + 1:pos + 1]
    assert block[0::2] == [m.vocab.finger(f) for f in hand_fingers(hand)]
    assert all(seq.labels[pos - 2 * K + 1 + 2 * k] == IGNORE for k in range(K))  # forced: not targets
    assert all(seq.labels[pos - 2 * K + 2 + 2 * k] == block[2 * k + 1] for k in range(K))
    assert seq.ids[pos + 1:pos + 1 + len(bins)] == [m.vocab.bin(b) for b in bins]


@pytest.fixture(scope="module")
def trained_contacts(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tiny_contacts")
    summary = train("tiny", FIXTURE, str(out), overrides={"stage1_epochs": 3, "stage2_epochs": 6, **TINY_CONTACTS})
    return out, summary


def test_tiny_contact_config_trains_and_its_losses_fall(trained_contacts):
    out, summary = trained_contacts
    log = json.loads((out / "train_log.json").read_text())
    s1 = [r for r in log if r["stage"] == "stage1"]
    s2 = [r for r in log if r["stage"] == "stage2"]
    loss = lambda rs: np.mean([r["loss"] for r in rs])
    assert loss(s1[-3:]) < 0.9 * loss(s1[:3]) and loss(s2[-5:]) < 0.7 * loss(s1[:3])
    acc = lambda rs: np.mean([r["contact_acc"] for r in rs])
    assert acc(s2[-5:]) > acc(s1[:3]) + 0.15  # the entries are learned, not only the text (0.1 -> 0.4 here)
    assert summary["contact_entries"]["stage2"]["entries"] > 0
    assert 0 < summary["contact_entries"]["stage2"]["touching_fraction"] < 1
    m = make_agent("graspllm", checkpoint=out).model
    assert m.cfg.contact_tokens and m.vocab.n_points == m.encoder.cfg.n_groups
    o = obs_of("mug_000", "shadow", "Grasp the mug.")
    text, grasps = m.chat(o["points"], o["scale"], ["Grasp the mug."], max_new=40)
    assert grasps and text.count("<contacts>") == len(grasps)  # every grasp it writes carries its entries
    again = m.fmt.answer_ids(text)  # the text re-encodes with every grasp's block
    assert sum(m.vocab.is_finger(t) for t in again) == sum(len(hand_fingers(h)) for h, _ in grasps)
    # a history in text form, with and without its <contacts> block, encodes to the training ids
    conv = next(c for c in load_dataset(FIXTURE).conversations if c.type == "cross_hand")
    ds = load_dataset(FIXTURE)
    targets = dataset_contacts(m.encoder, ds, conv.grasp_ids)
    seq = m.fmt.conversation(conv, {g.grasp_id: (g.hand, g.vector) for g in ds.grasps}, 10_000, targets)
    u = m.fmt.user_turn(conv.conversations[0]["value"], True)
    gid = conv.grasp_ids[0]
    g = ds.grasp(gid)
    block = f"<contacts>{m.fmt.contacts_text(g.hand, targets[gid])}</contacts> "
    answer = conv.conversations[1]["value"].replace(f"<hand:{g.hand}> ", f"<hand:{g.hand}> {block}", 1)
    assert seq.ids[:len(u)] == u and seq.ids[len(u):len(u) + len(m.fmt.answer_ids(answer))] == m.fmt.answer_ids(answer)
    with pytest.raises(ValueError, match="needs the .* grasp's contacts"):
        m.fmt.answer_ids(conv.conversations[1]["value"])
    with pytest.raises(ValueError, match="bad entry 'palm:3'"):
        m.fmt.answer_ids(answer.replace("<contacts>", "<contacts>palm:3 ", 1))


class Interrupted(Exception):
    pass


def test_contact_training_resumes_to_the_same_state(tmp_path, monkeypatch):
    """Killed mid-stage 2 and rerun, training ends bit-identical to an uninterrupted run (weights, losses)."""
    import agents.graspllm.train as tr

    torch.set_num_threads(1)
    over = {"stage1_max_steps": 2, "stage2_max_steps": 4, "save_every": 2, **TINY_CONTACTS}
    train("tiny", FIXTURE, str(tmp_path / "straight"), overrides=over)
    real = tr.save_state

    def save_then_die(model, state, out, opt, sched, name):
        real(model, state, out, opt, sched, name)
        if name == "stage2" and opt is not None:
            raise Interrupted  # the state of stage 2 step 2 is on disk
    monkeypatch.setattr(tr, "save_state", save_then_die)
    with pytest.raises(Interrupted):
        train("tiny", FIXTURE, str(tmp_path / "resumed"), overrides=over)
    monkeypatch.setattr(tr, "save_state", real)
    saved = torch.load(tmp_path / "resumed" / "state.pt", weights_only=False)["state"]
    assert saved["stage2"]["step"] == 2 and not saved["stage2"]["done"]
    train("tiny", FIXTURE, str(tmp_path / "resumed"), overrides=over)
    from safetensors.torch import load_file

    a, b = (load_file(str(tmp_path / d / "model.safetensors")) for d in ("straight", "resumed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    la, lb = (json.loads((tmp_path / d / "train_log.json").read_text()) for d in ("straight", "resumed"))
    assert [r["loss"] for r in la] == [r["loss"] for r in lb] and len(la) == 6


def test_checkpoints_without_the_switch_load_as_the_paper_model(trained, tmp_path):
    """A config.json written before contact tokens existed (no such key) loads with them off and decodes as before."""
    import shutil

    out, _ = trained
    old = tmp_path / "old"
    shutil.copytree(out, old, ignore=shutil.ignore_patterns("state.pt", "encoder_cache.pt"))
    meta = json.loads((old / "config.json").read_text())
    assert meta["config"].pop("contact_tokens") is False
    (old / "config.json").write_text(json.dumps(meta))
    a, b = make_agent("graspllm", checkpoint=out), make_agent("graspllm", checkpoint=old)
    assert not b.model.cfg.contact_tokens and len(b.model.vocab) == len(a.model.vocab)
    for hand in HANDS:
        o = obs_of("cube_6cm", hand)
        assert np.array_equal(a.act(o).to_vector(), b.act(o).to_vector()) and b.last_contacts == {}


def test_standardised_tokens_keep_what_tells_an_objects_tokens_apart(ds):
    """The frozen encoder's tokens are one shared vector plus a ~1 % residual: standardised over the object's
    tokens, each channel has mean 0 and spread 1 and keeps the residual's order; a model with the switch feeds
    the adaptor those (a model without it the raw tokens, as every earlier checkpoint)."""
    from agents.graspllm.model import standardise_tokens

    g = torch.Generator().manual_seed(0)
    t = 15.0 + 0.01 * torch.randn(2, 16, 8, generator=g)
    z = standardise_tokens(t)
    assert torch.allclose(z.mean(-2), torch.zeros(2, 8), atol=1e-4) and torch.allclose(z.std(-2), torch.ones(2, 8), atol=1e-3)
    assert torch.equal(z.argsort(-2), t.argsort(-2))
    raw = GraspLLM(get_config("tiny", **TINY_CONTACTS), ds.bounds)
    std = GraspLLM(get_config("tiny", standardise_tokens=True, **TINY_CONTACTS), ds.bounds)
    std.load_state_dict(raw.state_dict())
    ids = torch.tensor([[POINT_SLOT] * raw.encoder.cfg.n_groups])
    tok = 15.0 + 0.01 * torch.randn(1, raw.encoder.cfg.n_groups, raw.encoder.cfg.width, generator=g)
    with torch.no_grad():
        a, b = raw.embed(ids, tok, torch.ones(1)), std.embed(ids, tok, torch.ones(1))
    assert b[0].std(0).mean() > 10 * a[0].std(0).mean()  # the LLM now reads 64 different tokens, not near-copies
