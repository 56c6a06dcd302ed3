"""Fitting proposals on the observed cloud (agents.fitting.fit_grasps) and the `fitted` wrapper agent."""
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.base import make_agent
from agents.evaluate import main, read_records
from agents.fitted import candidates
from agents.fitting import depth_cm, fit_grasps, hand_volume
from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.hands.surface import hand_points
from mg_env.metrics.geometry import hand_geoms, hand_signed_distance
from mg_env.objects import load_asset

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
HANDS = ["allegro", "shadow", "panda"]


@pytest.fixture(scope="module")
def cube():
    pc = load_asset("cube_6cm").point_cloud()
    return np.asarray(pc.points), np.asarray(pc.normals)


@pytest.fixture(scope="module")
def fixture_grasps():
    """{hand: [ground-truth grasps on cube_6cm]} of the fixture dataset."""
    from agents.samples import load_samples

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fixture predates recorded geometry: irrelevant here
        samples = load_samples(FIXTURE, "all")
    return {h: [Grasp.from_vector(h, s.gt_vector) for s in samples if s.hand == h and s.object_id == "cube_6cm"]
            for h in HANDS}


def _pushed_in(g: Grasp, metres: float) -> Grasp:
    a = g.to_matrix()[:3, :3] @ np.asarray(g.spec.approach)
    return Grasp(g.hand, g.position + metres * a, g.rotation, g.joints)


@pytest.mark.parametrize("hand", HANDS)
def test_fit_kinematics_and_geoms_are_the_numpy_ones(hand):
    """The fit's torch FK equals spec.link_poses; its geom depths equal metrics.geometry's (primitives
    exactly, convex meshes never shallower: a superset polytope of MESH_PLANES planes)."""
    spec = get_hand(hand)
    vol = hand_volume(hand)
    rng = np.random.default_rng(0)
    lim = spec.joint_limits
    for _ in range(2):
        v = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-1, 1, 3), rng.uniform(lim[:, 0], lim[:, 1])])
        g = Grasp.from_vector(hand, v)
        ref = spec.link_poses(g.to_matrix(), g.joints)
        P = vol.fk.link_poses(torch.as_tensor(v[None], dtype=vol.fk.dtype, device=vol.fk.device))
        got = P[0].detach().cpu().double().numpy()
        for i, name in enumerate(vol.fk.link_names):
            np.testing.assert_allclose(got[i], ref[name], atol=2e-6, err_msg=f"{hand} {name}")
        # points around the hand's surface: some inside its geoms, some outside
        surf = vol.fk.surface_points(None, P)[0].detach().cpu().double().numpy()
        x = surf[rng.choice(len(surf), 400)] + rng.normal(0, 0.005, (400, 3))
        want = hand_signed_distance(spec, ref, x)
        xt = torch.as_tensor(x, dtype=vol.fk.dtype, device=vol.fk.device)
        b, gi, m = vol.near_pairs(P, xt, 0.0)
        sd = vol.pair_signed_distance(P, xt, b, gi, m).detach().cpu().double().numpy()
        mine = np.full(len(x), np.inf)
        np.minimum.at(mine, m.cpu().numpy(), sd)
        inside = want < 0
        assert inside.sum() > 20 and (~inside).sum() > 20
        mesh = any(gm.type == "mesh" for gm in hand_geoms(spec))
        assert np.all(mine[inside] <= want[inside] + 1e-5)  # never shallower
        close = np.abs(mine[inside] - want[inside]) < (1e-3 if mesh else 1e-5)
        assert close.mean() > (0.95 if mesh else 0.999)


def test_a_proposal_1cm_inside_the_cube_is_pushed_out(cube, fixture_grasps):
    pts, nrm = cube
    for hand in ("allegro", "shadow"):
        # the first two that 1 cm along the approach axis puts > 5 mm deep (some slide past an edge)
        props = [p for p in (_pushed_in(g, 0.01) for g in fixture_grasps[hand]) if depth_cm(p, pts) > 0.5][:2]
        assert len(props) == 2
        before = [depth_cm(g, pts) for g in props]
        fitted = fit_grasps(props, pts, nrm)
        for p, f, d0 in zip(props, fitted, before):
            assert f is not p and depth_cm(f, pts) <= 0.1, (hand, d0, depth_cm(f, pts))
            assert np.linalg.norm(f.position - p.position) < 0.02  # near the proposal: a correction, not a new grasp


def test_fit_never_raises_cloud_penetration_and_keeps_joints_within_limits(cube):
    pts, nrm = cube
    agent = make_agent("random", seed=3)
    improved = 0
    for hand in HANDS:
        obs = {"points": pts, "normals": nrm, "hand": hand}
        props = [agent.act(obs) for _ in range(2)]
        fitted = fit_grasps(props, pts, nrm)
        lim = get_hand(hand).joint_limits
        for p, f in zip(props, fitted):
            d0, d1 = depth_cm(p, pts), depth_cm(f, pts)
            assert d1 <= d0
            assert np.all(f.joints >= lim[:, 0]) and np.all(f.joints <= lim[:, 1])
            assert np.linalg.norm(f.rotation) <= np.pi + 1e-9
            improved += d1 < d0 - 0.1
    assert improved >= 2  # of 6; the fit does move hands out, it does not only return its input


def _finger_points(grasp: Grasp, links) -> np.ndarray:
    spec = grasp.spec
    hp = hand_points(spec)
    posed = hp.posed(spec.link_poses(grasp.to_matrix(), grasp.joints))
    return posed[np.isin(np.asarray(hp.link_names)[hp.link_index], links)]


def test_a_finger_given_a_target_region_is_pulled_onto_it(cube, fixture_grasps):
    pts, nrm = cube
    gt = fixture_grasps["panda"][0]
    g = Grasp("panda", gt.position, gt.rotation, np.minimum(gt.joints + 0.02, 0.08))  # opened: fingers off the cube
    left = _finger_points(g, g.spec.fingers["left"])
    c = pts[np.argmin(np.linalg.norm(left[:, None] - pts[None], axis=-1).min(0))]
    region = pts[np.argsort(np.linalg.norm(pts - c, axis=1))[:30]]  # the cloud patch nearest the left finger

    def gap(grasp):
        return np.linalg.norm(_finger_points(grasp, grasp.spec.fingers["left"])[:, None] - region[None], axis=-1).min()

    (f,) = fit_grasps([g], pts, nrm, targets=[{"left": region}])
    assert gap(g) > 0.005 and gap(f) < 0.5 * gap(g), (gap(g), gap(f))
    with pytest.raises(ValueError, match="targets name fingers"):
        fit_grasps([g], pts, nrm, targets=[{"thumb": region}])


def test_fitted_agent_through_the_evaluation_command(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--dataset", str(FIXTURE), "--split", "all", "--limit", "1", "--out", str(out), "--no-progress"]
    assert main(["--agent", "fitted", "--agent-arg", "base=random", "--agent-arg", "n_candidates=2",
                 "--agent-arg", "rank=after", *args]) == 0
    assert "| random+fit |" in capsys.readouterr().out
    recs = read_records(out / "records.jsonl")
    assert len(recs) == 3 and all(np.isfinite(r["cd_cm"]) for r in recs)
    stats = json.loads((out / "summary.json").read_text())["meta"]["agent_stats"]
    assert stats["grasps"] == 3 and stats["candidates"] == 3  # the random agent proposes one
    with pytest.raises(ValueError, match="rank must be one of"):
        make_agent("fitted", base="random", rank="sideways")
    with pytest.raises(ValueError, match="n_candidates must be an integer >= 1"):
        main(["--agent", "fitted", "--agent-arg", "base=random", "--agent-arg", "n_candidates=0",
              *args[:-3], "--out", str(tmp_path / "bad")])


def test_retrieval_proposes_its_k_nearest_transfers(cube):
    pts, nrm = cube
    agent = make_agent("fitted", base="retrieval", n_candidates=3,
                       base_args={"dataset": str(FIXTURE), "split": "all", "cache": False})
    obs = {"points": pts, "normals": nrm, "hand": "panda", "object": "cube_6cm", "instruction": "pick it up"}
    props = candidates(agent.base, obs, 3)
    assert len(props) == 3 and len({tuple(p.to_vector()) for p in props}) == 3
    g = agent.act(obs)
    assert g.hand == "panda" and agent.counts["candidates"] == 3 and agent.counts["fitted"] == 1  # rank="before"


def test_fitted_contact_model_pulls_onto_its_predicted_regions(cube):
    """A base that predicts its fingers' contacts (a contact-token graspllm) gives the fit those regions as
    targets: the fitted grasp is fit_grasps' with them (not the plain fit), the targeted finger ends nearer its
    region than in the proposal, the cloud penetration does not rise and the joints stay within limits."""
    from agents.graspllm.agent import GraspLLMAgent
    from agents.graspllm.config import get_config
    from agents.graspllm.model import GraspLLM
    from mg_env.datasets import load_dataset

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fixture predates recorded geometry: irrelevant here
        bounds = load_dataset(FIXTURE).bounds
    model = GraspLLM(get_config("tiny", contact_tokens=True), bounds)
    pts, nrm = cube
    obs = {"points": pts, "normals": nrm, "scale": np.array([np.linalg.norm(pts, axis=1).max()], np.float32),
           "hand": "panda", "object": "cube_6cm", "instruction": "pick it up"}
    base = GraspLLMAgent(model=model)
    steered = {"left": [0.0, 0.03, 0.0], "right": "none"}  # the left finger onto the cube's +y face
    base.propose = lambda o, n: GraspLLMAgent.propose(base, o, n, contacts=steered)  # what the wrapper asks for
    agent = make_agent("fitted", base=base)
    g = agent.act(obs)
    proposal = Grasp.from_vector("panda", base.model.grasp_with_contacts(
        pts, obs["scale"], base.question(obs, "panda"), "panda", contacts=steered)[0])
    regions = base.contact_regions(obs)
    assert set(regions) == {"left"} and agent.counts["contact_targeted"] == 1
    (want,) = fit_grasps([proposal], pts, nrm, targets=[regions])
    (plain,) = fit_grasps([proposal], pts, nrm)
    np.testing.assert_allclose(g.to_vector(), want.to_vector())
    assert not np.allclose(g.to_vector(), plain.to_vector())

    def gap(grasp):
        return np.linalg.norm(_finger_points(grasp, grasp.spec.fingers["left"])[:, None] - regions["left"][None], axis=-1).min()

    assert gap(g) < gap(proposal), (gap(proposal), gap(g))
    assert depth_cm(g, pts) <= depth_cm(proposal, pts)
    lim = get_hand("panda").joint_limits
    assert np.all(g.joints >= lim[:, 0]) and np.all(g.joints <= lim[:, 1])
    plain_agent = make_agent("fitted", base=base, contacts=False)
    np.testing.assert_allclose(plain_agent.act(obs).to_vector(), plain.to_vector())
    assert plain_agent.counts["contact_targeted"] == 0
    with pytest.raises(ValueError, match="contacts must be true or false"):
        make_agent("fitted", base=base, contacts="yes")
