"""Agents: construction by name, hands, seeds, saving / loading, and what each baseline proposes."""
from pathlib import Path

import numpy as np
import pytest

from agents.base import DEFAULT_CHECKPOINTS, available_agents, default_checkpoint, make_agent, parse_agent_args
from agents.common import hand_centre, rotation_facing, shape_descriptor
from mg_env.grasp import POSITION_LIMIT, Grasp
from mg_env.hands import HANDS, get_hand

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
BASELINES = ("random", "retrieval", "synthesis", "cvae", "oracle", "far")


def fixture_obs(hand: str, object_id: str = "mug_000", instruction: str = "Pick up the mug.") -> dict:
    """An observation exactly as the env returns it (the env builds it from the same asset cloud)."""
    from mg_env.objects import load_asset

    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
            "hand": list(HANDS).index(hand), "object": object_id, "instruction": instruction}


@pytest.fixture(scope="module")
def cvae_checkpoint(tmp_path_factory):
    """A tiny CVAE trained for a few steps on the fixture (enough to test the plumbing, not quality)."""
    from agents.train_cvae import main

    out = tmp_path_factory.mktemp("cvae")
    main(["--dataset", str(FIXTURE), "--out", str(out), "--max-steps", "3", "--z-scales", "0", "1",
          "--val-env-limit", "1", "--n-points", "128", "--width", "64", "--point-width", "64"])
    return out


def build(name: str, cvae_ckpt=None):
    if name == "retrieval":
        return make_agent(name, dataset=str(FIXTURE), split="all")
    if name == "synthesis":
        return make_agent(name, batch=4, steps=10, panda_candidates=2)
    if name == "cvae":
        return make_agent(name, checkpoint=cvae_ckpt)
    return make_agent(name)


def test_every_builtin_is_registered():
    assert set(BASELINES) <= set(available_agents())


@pytest.mark.parametrize("name", BASELINES)
def test_agent_proposes_valid_grasps_for_every_hand(name, request):
    ckpt = request.getfixturevalue("cvae_checkpoint") if name == "cvae" else None
    agent = build(name, ckpt)
    for hand in ("allegro", "shadow", "panda"):
        obs = fixture_obs(hand)
        if agent.needs_ground_truth:
            obs["ground_truth"] = Grasp("panda", [0, 0, 0.2], [np.pi, 0, 0], [0.04]).to_vector() \
                if hand == "panda" else np.concatenate([[0, 0, 0.2, 0, 0, 0], get_hand(hand).open_pose])
        agent.seed(3)
        g = agent.act(obs)
        assert isinstance(g, Grasp) and g.hand == hand
        g.validated()  # finite, wrist within the env's range: no ValueError
        agent.seed(3)
        np.testing.assert_array_equal(agent.act(obs).to_vector(), g.to_vector())  # same seed, same grasp


def test_unknown_agent_and_bad_arguments_are_clear():
    with pytest.raises(ValueError, match="unknown agent 'nope'.*random"):
        make_agent("nope")
    with pytest.raises(ValueError, match="key=value"):
        parse_agent_args(["batch"])
    assert parse_agent_args(["batch=4", "name=x", "w=[1, 2]"]) == {"batch": 4, "name": "x", "w": [1, 2]}
    with pytest.raises(ValueError, match=r"agent 'random'.*'dataset'.*its options: \['standoff', 'seed'\]"):
        make_agent("random", dataset="x")
    with pytest.raises(ValueError, match="standoff"):
        make_agent("random", standoff=[0.05, 0.01])
    with pytest.raises(ValueError, match="needs dataset"):
        make_agent("retrieval")
    with pytest.raises(ValueError, match="no default checkpoint.*cvae"):
        default_checkpoint("random")
    with pytest.raises(ValueError, match=r"agent 'cvae'.*'bogus'.*its options: \[.*'seed'"):  # the checkpoint path too
        make_agent("cvae", checkpoint="agents/checkpoints/cvae_v0h", bogus=1)


def test_missing_checkpoints_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_agent("cvae", checkpoint=tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="model.pt"):
        make_agent("cvae", checkpoint=tmp_path)  # exists, but holds no model
    with pytest.raises(FileNotFoundError, match="index.npz"):
        make_agent("retrieval", checkpoint=tmp_path)
    with pytest.raises(NotImplementedError, match="cannot be loaded"):
        make_agent("random", checkpoint=tmp_path)


def test_unsupported_hand_is_a_clear_error():
    agent = make_agent("retrieval", dataset=str(FIXTURE), split="all", hands=["panda"])
    assert agent.hands == ("panda",)
    with pytest.raises(ValueError, match=r"supports hands \['panda'\], not 'allegro'"):
        agent.act(fixture_obs("allegro"))


def test_random_agent_faces_the_object_from_near_its_surface():
    agent = make_agent("random", seed=0)
    for hand in ("allegro", "shadow", "panda"):
        spec = get_hand(hand)
        obs = fixture_obs(hand)
        centre = obs["points"].mean(0)
        for k in range(10):
            agent.seed(k)
            g = agent.act(obs)
            R = g.to_matrix()[:3, :3]
            h = g.position + R @ np.asarray(hand_centre(hand))  # hand centre in the object frame
            approach = R @ np.asarray(spec.approach)
            to_centre = (centre - h) / np.linalg.norm(centre - h)
            assert approach @ to_centre > 0.999
            assert np.min(np.linalg.norm(obs["points"] - h, axis=1)) <= 0.03 + 1e-6
            lim = spec.joint_limits
            assert np.all(g.joints >= lim[:, 0]) and np.all(g.joints <= lim[:, 1])
            assert np.all(np.abs(g.position) <= POSITION_LIMIT)


def test_rotation_facing_points_the_approach_axis():
    for hand in ("allegro", "shadow", "panda"):
        spec = get_hand(hand)
        d = np.array([0.3, -0.5, 0.8])
        R = rotation_facing(spec, d, roll=1.0)
        np.testing.assert_allclose(R @ np.asarray(spec.approach), d / np.linalg.norm(d), atol=1e-9)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_shape_descriptor_tells_objects_apart():
    from mg_env.objects import load_asset

    cube, mug = (load_asset(o).point_cloud().points for o in ("cube_6cm", "mug_000"))
    d_cube, d_mug = shape_descriptor(cube), shape_descriptor(mug)
    np.testing.assert_array_equal(shape_descriptor(cube), d_cube)  # deterministic
    np.testing.assert_allclose(d_cube[:3], [0.6, 0.6, 0.6], atol=0.01)  # a 6 cm cube: extents in dm
    assert np.linalg.norm(d_cube - d_mug) > 0.1


def test_retrieval_returns_the_training_grasp_on_its_own_object():
    """Querying with a training sample's own object and instruction returns that sample's grasp
    unchanged (frames equal, scale ratio 1, no penetration to back off from)."""
    from agents.samples import load_samples

    agent = make_agent("retrieval", dataset=str(FIXTURE), split="all")
    s = next(x for x in load_samples(FIXTURE, "all") if x.hand == "allegro" and x.object_id == "cube_6cm")
    g = agent.act(fixture_obs("allegro", "cube_6cm", s.instruction))
    gt = agent.index["grasp"][agent.nearest(fixture_obs("allegro", "cube_6cm", s.instruction)), :22]
    np.testing.assert_allclose(g.to_vector(), gt, atol=1e-5)


def test_retrieval_transfers_to_an_unseen_object():
    """Index of the cube only, query the mug: the grasp moves to the mug's frame and scale."""
    from agents.common import object_frame

    agent = make_agent("retrieval", dataset=str(FIXTURE), split="all", objects=["cube_6cm"], backoff=False)
    obs = fixture_obs("allegro", "mug_000")
    i = agent.nearest(obs)
    assert agent.index["object"][i] == "cube_6cm"
    g = agent.act(obs)
    v = agent.index["grasp"][i, :22]
    np.testing.assert_allclose(g.rotation, v[3:6])
    np.testing.assert_allclose(g.joints, v[6:])
    c_q, s_q = object_frame(obs["points"])
    R = g.to_matrix()[:3, :3]
    h_t = v[:3] + R @ np.asarray(hand_centre("allegro")) - agent.index["centre"][i]
    h_q = g.position + R @ np.asarray(hand_centre("allegro")) - c_q
    np.testing.assert_allclose(h_q, h_t * s_q / agent.index["scale"][i], atol=1e-9)


def test_retrieval_and_cvae_save_and_load(tmp_path, cvae_checkpoint):
    a = make_agent("retrieval", dataset=str(FIXTURE), split="all", objects=["cube_6cm"])
    b = make_agent("retrieval", checkpoint=a.save(tmp_path / "r"))
    c = make_agent("cvae", checkpoint=cvae_checkpoint)
    d = make_agent("cvae", checkpoint=c.save(tmp_path / "c"))
    for x, y in ((a, b), (c, d)):
        for hand in ("allegro", "panda"):
            obs = fixture_obs(hand)
            x.seed(1)
            y.seed(1)
            np.testing.assert_allclose(x.act(obs).to_vector(), y.act(obs).to_vector(), atol=1e-6)


def test_cvae_codec_round_trip():
    from agents.cvae import GraspCodec
    from mg_env.reference_grasps import good_grasps

    codec = GraspCodec(("allegro", "shadow", "panda"))
    for hand in codec.hands:
        _, g = good_grasps()[hand]
        v = g.to_vector().astype(np.float64)
        x = codec.encode(hand, v, 0.07)
        assert x.shape == (codec.dim,) and np.all(x[codec.mask(hand) == 0] == 0)
        back = codec.decode(hand, x, 0.07)
        np.testing.assert_allclose(Grasp.from_vector(hand, back).to_matrix(), g.to_matrix(), atol=1e-5)
        np.testing.assert_allclose(back[6:], v[6:], atol=1e-5)


def test_synthesis_candidates_are_cached_and_timed():
    agent = make_agent("synthesis", batch=4, steps=10, panda_candidates=2)
    obs = fixture_obs("allegro", "cube_6cm")
    agent.act(obs)
    agent.act(obs)
    s = agent.stats()
    assert s["batches"] == 1 and s["candidates"] == 4 and s["cpu_s_per_candidate"] > 0


def test_retrieval_candidates_keep_the_best_fitting_transfer():
    from scipy.spatial import cKDTree

    from agents.fitting import fit_cost

    agent = make_agent("retrieval", dataset=str(FIXTURE), split="all", objects=["cube_6cm"], candidates=3)
    obs = fixture_obs("allegro", "mug_000")
    rows = agent.neighbours(obs, 3)
    assert len(rows) == len({agent.index["grasp_id"][i] for i in rows}) == 2  # the cube has 2 Allegro grasps
    tree = cKDTree(obs["points"])
    fits = [fit_cost(agent.transfer(i, obs), obs["points"], tree) for i in rows]
    np.testing.assert_allclose(agent.act(obs).to_vector(), agent.transfer(rows[int(np.argmin(fits))], obs).to_vector())
    # a hand pushed 2 cm into the object fits worse than the same hand touching it (the cube's own grasp)
    cube = fixture_obs("allegro", "cube_6cm")
    g = agent.act(cube)
    a = g.to_matrix()[:3, :3] @ np.asarray(get_hand("allegro").approach)
    deep = Grasp("allegro", g.position + 0.02 * a, g.rotation, g.joints)
    assert fit_cost(deep, cube["points"]) > fit_cost(g, cube["points"]) + 1.0


def test_cvae_samples_keep_the_best_fit(cvae_checkpoint):
    from agents.fitting import fit_cost

    agent = make_agent("cvae", checkpoint=cvae_checkpoint, samples=4)
    obs = fixture_obs("allegro")
    agent.seed(2)
    decoded = agent.decode_batch([obs] * 4)
    agent.seed(2)
    best = agent.act(obs)
    fits = [fit_cost(g, obs["points"]) for g in decoded]
    np.testing.assert_allclose(best.to_vector(), decoded[int(np.argmin(fits))].to_vector())
    with pytest.raises(ValueError, match="samples"):
        make_agent("cvae", checkpoint=cvae_checkpoint, samples=0)


def test_retrieval_can_leave_the_observed_object_out():
    """leave_out_query: on an object of its own index, retrieval transfers another object's grasp."""
    agent = make_agent("retrieval", dataset=str(FIXTURE), split="all", leave_out_query=True, candidates=3)
    plain = make_agent("retrieval", dataset=str(FIXTURE), split="all", candidates=3)
    obs = fixture_obs("allegro", "cube_6cm")
    assert {str(plain.index["object"][i]) for i in plain.neighbours(obs, 3)} >= {"cube_6cm"}
    assert {str(agent.index["object"][i]) for i in agent.neighbours(obs, 3)} == {"mug_000"}


def test_default_checkpoints_are_in_the_tree_and_load_with_no_path():
    """One current checkpoint per learned agent, named in the index, loaded when no path is given."""
    index = (default_checkpoint("cvae").parent / "README.md").read_text()
    for name, folder in DEFAULT_CHECKPOINTS.items():
        assert default_checkpoint(name).is_dir() and f"`{folder}`" in index, name
        assert not list(default_checkpoint(name).rglob("state.pt")), f"{folder}: resume state committed"
    assert make_agent("cvae").name == "cvae"
    refined = make_agent("refined", base="random")
    assert refined.refiner is not None and refined.name == "random+refiner"


def test_retrieval_index_is_cached_on_disk_by_dataset_and_settings(tmp_path, monkeypatch):
    """The second construction reads the index from the cache (no embedding, no cloud); another
    setting or a changed dataset file is another key, and a file that no longer matches its checksum
    is refused rather than served from the cache."""
    import shutil

    import agents.retrieval as R

    monkeypatch.setenv("MG_ENV_CACHE", str(tmp_path / "cache"))
    first = make_agent("retrieval", dataset=str(FIXTURE), split="all")
    assert len(list((tmp_path / "cache" / "retrieval").glob("*.npz"))) == 1

    def no_build(*a, **k):
        raise AssertionError("index rebuilt although cached")

    monkeypatch.setattr(R, "build_index", no_build)
    second = make_agent("retrieval", dataset=str(FIXTURE), split="all")
    assert set(first.index) == set(second.index)
    for k in first.index:
        np.testing.assert_array_equal(first.index[k], second.index[k])
    assert R.index_key(FIXTURE, "all", ["panda"]) != R.index_key(FIXTURE, "all")
    copy = tmp_path / "ds"
    shutil.copytree(FIXTURE, copy)
    assert R.index_key(copy, "all") == R.index_key(FIXTURE, "all")  # content, not the folder's name
    (copy / "bounds.json").write_text("{}")
    with pytest.raises(ValueError, match="bounds.json changed since the build"):
        R.index_key(copy, "all")
