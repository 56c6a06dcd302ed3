"""Grasp synthesis: contact candidates, the dexterous optimiser, the antipodal gripper sampler,
and the physics filter. Budgets are small (2-core CPU)."""
import numpy as np
import pytest
import torch

from mg_env.grasp import Grasp
from mg_env.objects import load_asset

from dataset_tools.synth.contacts import derive, load_candidates
from dataset_tools.synth.filter import PhysicsFilter
from dataset_tools.synth.gripper import MAX_WIDTH, AntipodalSampler
from dataset_tools.synth.optimizer import DexOptimizer, OptimConfig


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_contact_candidates_on_fingers_and_palm(hand):
    from mg_env.hands import get_hand

    spec = get_hand(hand)
    c = load_candidates(hand)
    assert 60 <= len(c) <= 200
    fingers = {spec.finger_of_link(l) for l in c.link_names}
    assert set(spec.fingers) <= fingers | {"little"} and "other" not in fingers
    assert "thumb" in fingers and "index" in fingers
    d = derive(spec)  # the stored file is what the code derives
    assert d.link_names == c.link_names and np.allclose(d.points, c.points, atol=1e-5)


def test_energy_terms_respond():
    torch.set_num_threads(1)
    opt = DexOptimizer("allegro", OptimConfig(batch=4), device="cpu")
    asset = load_asset("cube_6cm")
    g = opt.initial(asset, np.random.default_rng(0))
    cidx = torch.zeros(4, 4, dtype=torch.long)
    obj = opt.object_field(asset)
    e = opt.energy(g, cidx, obj)
    assert all(bool((v >= 0).all()) for v in e.values())
    g2 = g.clone()
    g2[:, :3] = 0.0  # wrist at the object centre: deep penetration
    assert float(opt.energy(g2, cidx, obj)["pen"].min()) > float(e["pen"].max())
    x = torch.tensor([[[0.0, 0.0, 0.05], [0.0, 0.0, 0.0]]])
    d, n = obj.sdf(x)
    assert abs(float(d[0, 0]) - 0.02) < 2e-3 and float(d[0, 1]) < -0.025
    assert float(n[0, 0, 2]) > 0.9


def _optimise_and_filter(hand, obj, batch, steps, n_test, seed=0):
    torch.set_num_threads(1)
    opt = DexOptimizer(hand, OptimConfig(batch=batch, steps=steps), device="cpu")
    res = opt.run(load_asset(obj), seed=seed)
    filt = PhysicsFilter(hand, obj)
    order = [i for i in np.argsort(res["energy"]["total"]) if res["selected"][i]][:n_test]
    kept = [filt.test(Grasp.from_vector(hand, res["grasps"][i]))[0] for i in order]
    return res, kept


@pytest.mark.slow
def test_optimizer_allegro_lowers_energy_and_lifts():
    res, kept = _optimise_and_filter("allegro", "cube_6cm", batch=24, steps=120, n_test=8)
    assert res["energy"]["total"].mean() < res["energy_init"].mean()
    assert np.median(res["energy"]["total"]) < np.median(res["energy_init"])
    assert sum(kept) >= 1


@pytest.mark.slow
def test_optimizer_shadow_lifts():
    res, kept = _optimise_and_filter("shadow", "sphere_6cm", batch=24, steps=120, n_test=10)
    assert res["energy"]["total"].mean() < res["energy_init"].mean()
    assert sum(kept) >= 1


def test_gripper_sampler_panda_lifts():
    asset = load_asset("cube_6cm")
    gs = AntipodalSampler().sample(asset, 6, np.random.default_rng(0))
    assert len(gs) == 6
    for g in gs:
        assert g.hand == "panda" and 0 < g.joints[0] <= MAX_WIDTH
        R = g.to_matrix()[:3, :3]
        assert abs(R[:, 1] @ R[:, 2]) < 1e-9  # finger axis perpendicular to the approach
    filt = PhysicsFilter("panda", "cube_6cm")
    kept = [filt.test(g)[0] for g in gs]
    assert sum(kept) >= 3
    assert filt.n_tested == 6


def test_filter_records_info_and_rounds():
    filt = PhysicsFilter("panda", "cube_4cm")
    ok, g, info = filt.test(Grasp("panda", [0, 0, 0.105], [np.pi, 0, 0], [0.04]))
    assert ok and info["success"] and info["max_penetration"] <= filt.env.physics.max_initial_penetration
    assert len(info["closed_grasp"]) == 7  # the hand as closed, for the contact annotation
    assert np.allclose(g.to_vector(), np.round(g.to_vector(), 5))
    ok, _, info = filt.test(Grasp("panda", [0, 0, 0.3], [np.pi, 0, 0], [0.04]))  # misses the object
    assert not ok and not info["success"]


# --- shared hand geometry: the optimiser's torch signed distance is the metrics' numpy one -------
@pytest.mark.parametrize("hand", ["allegro", "shadow", "panda"])
def test_torch_hand_geometry_agrees_with_metrics(hand):
    from mg_env.hands import get_hand
    from mg_env.metrics.geometry import geom_signed_distance, hand_geoms, hand_signed_distance, link_poses

    torch.set_num_threads(1)
    spec = get_hand(hand)
    opt = DexOptimizer(hand, OptimConfig(batch=2), device="cpu")
    rng = np.random.default_rng(0)
    for gi, g in enumerate(hand_geoms(spec)):
        x = rng.uniform(-1.2, 1.2, size=(300, 3)) * min(g.radius, 0.05)
        ref = geom_signed_distance(g, x)
        got = opt.geom.local_sd(torch.full((300,), gi), torch.tensor(x, dtype=torch.float32)).numpy()
        inside = ref < 0
        assert inside.any() and (~inside).any()
        assert np.allclose(got[inside], ref[inside], atol=2e-6)  # exact inside, every geom type
        if g.type == "mesh":  # outside: both positive (numpy: a lower bound, torch: hull planes)
            assert (got[~inside] > -2e-6).all()
        else:
            assert np.allclose(got, ref, atol=2e-6)
    # posed: the deepest object point inside the hand, culled pair search vs the dense numpy union
    q = spec.closed_pose(np.asarray(spec.open_pose), 0.3)
    v = np.concatenate([[0.01, -0.02, 0.03], [0.3, -0.2, 0.5], q])
    P = link_poses(spec, v)
    pts = np.concatenate([T[:3, 3] for T in P.values()])[None].reshape(-1, 3)
    pts = (pts[:, None] + rng.normal(0, 0.01, size=(len(pts), 40, 3))).reshape(-1, 3)
    ref = np.maximum(0, -hand_signed_distance(spec, P, pts))
    poses = opt.th.link_poses(torch.tensor(v, dtype=torch.float32)[None])
    total, deepest = opt.geom.penetration(poses, torch.tensor(pts, dtype=torch.float32))
    assert ref.max() > 0.002 and abs(float(deepest[0]) - ref.max()) < 2e-5
    assert float(total[0]) >= ref.sum() - 1e-4  # summed over (point, geom) pairs: >= the union's


def test_collision_shape_is_what_physics_sees():
    from dataset_tools.synth.optimizer import collision_shape
    from mg_env.metrics import object_query

    cube = load_asset("cube_6cm")  # one hull = the mesh: the two signed distances agree
    x = np.random.default_rng(0).uniform(-0.05, 0.05, size=(500, 3))
    assert np.allclose(collision_shape(cube).signed_distance(x), object_query(cube).signed_distance(x), atol=1e-5)
    mug = load_asset("mug_000")  # the hulls cover the mesh and bulge over its concave parts
    pc = mug.point_cloud(2048)
    sd = collision_shape(mug).signed_distance(pc.points - 0.001 * pc.normals)
    assert np.mean(sd < 0) > 0.97
    assert np.mean(collision_shape(mug).signed_distance(pc.points + 0.003 * pc.normals) < 0) > 0.1


def test_gripper_geometry_derived_from_spec():
    from dataset_tools.synth.gripper import gripper_geometry
    from mg_env.hands import get_hand

    geo = gripper_geometry(get_hand("panda"))
    assert np.allclose(np.abs(geo.finger_axis), [0, 1, 0]) and np.allclose(geo.approach, [0, 0, 1])
    assert abs(geo.max_opening - 0.08) < 1e-3 and abs(geo.joint_for(0.05) - 0.05) < 1e-3
    assert 0.09 < geo.depth[0] < geo.depth[1] < 0.112  # the pads, near the finger tips
    with pytest.raises(ValueError, match="one joint and two fingers"):
        gripper_geometry(get_hand("allegro"))


def test_synthesis_hints_in_hand_spec():
    from dataclasses import replace

    from mg_env.hands import get_hand
    from mg_env.hands.spec import SynthesisHints

    assert [get_hand(h).generator for h in ("allegro", "shadow", "panda")] == ["dexopt", "dexopt", "antipodal"]
    with pytest.raises(ValueError, match="synthesis.generator"):
        replace(get_hand("allegro"), synthesis=SynthesisHints("magic"))
    with pytest.raises(ValueError, match="init_joints"):
        replace(get_hand("allegro"), synthesis=SynthesisHints("dexopt", init_joints={"no_such_joint": (0, 1)}))


def test_generate_panda_parts_and_report():
    """The physics filter judges; kept grasps are spread over the parts the gripper can hold, and
    a pair short of its request says why, with the failures counted."""
    from dataset_tools.synth.generate import generate

    asset = load_asset("hammer_000")  # handle and head, both narrower than the 8 cm opening
    filt = PhysicsFilter("panda", "hammer_000")
    gen = generate(asset, "panda", 2, np.random.default_rng(0), filt)
    assert len(gen.kept) == 2 and gen.report["tested"] == filt.n_tested
    parts = gen.report["parts"]
    assert all(parts[p]["holdable"] for p in ("handle", "head"))
    assert parts["handle"]["kept"] >= 1 and parts["head"]["kept"] >= 1
    assert sum(p["kept"] for p in parts.values()) == 2
    filt = PhysicsFilter("panda", "cube_6cm")
    gen = generate(load_asset("cube_6cm"), "panda", 4, np.random.default_rng(0), filt, {"max_tests_factor": 0})
    assert gen.kept == [] and filt.n_tested == 0 and "reason" in gen.report and "budget 0" in gen.report["reason"]


# --- the "close" candidates (fast preset), the env's penetration rule as the gate, measured reasons ---
@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_sample_closed_touches_without_penetrating(hand):
    """Starts slid in and closed to contact: fingers touch the object, and most grasps pass the env's
    initial-penetration rule as placed (what the judge measures first)."""
    from mg_env.metrics.penetration import initial_penetration
    from mg_env.physics import PhysicsConfig

    torch.set_num_threads(1)
    asset = load_asset("cube_6cm")
    opt = DexOptimizer(hand, OptimConfig(batch=8), device="cpu")
    res = opt.sample_closed(asset, seed=0)
    assert res["grasps"].shape == (8, opt.spec.grasp_dim) and np.all(np.abs(res["grasps"][:, 3:6]) <= np.pi)
    assert np.all((res["energy"]["total"] >= 0) & (res["energy"]["total"] <= 1))
    start = opt.initial(asset, np.random.default_rng(0))
    closed = torch.tensor(res["grasps"][:, 6:], dtype=opt.dtype)
    assert float((closed - start[:, 6:]).abs().max()) > 0.1  # the fingers moved
    pen = [initial_penetration(opt.spec, Grasp.from_vector(hand, v), asset) for v in res["grasps"]]
    assert np.mean(np.array(pen) <= PhysicsConfig().max_initial_penetration) >= 0.5
    obj = opt.object_field(asset)
    d = obj.distance(opt._hand_points(opt.th.link_poses(torch.tensor(res["grasps"], dtype=opt.dtype))))
    assert float((d.min(1).values < 0.003).float().mean()) >= 0.75  # touching (or within 3 mm)


def test_generate_shadow_fast_keeps_grasps():
    from dataset_tools.synth.generate import generate

    torch.set_num_threads(1)
    filt = PhysicsFilter("shadow", "cube_4cm")
    gen = generate(load_asset("cube_4cm"), "shadow", 2, np.random.default_rng(0), filt)
    assert len(gen.kept) == 2 and all(info["success"] for _, info, _ in gen.kept)
    assert gen.report["tested"] <= 6 and "gated_penetration" in gen.report


def test_placeable_is_the_envs_initial_penetration_rule():
    filt = PhysicsFilter("panda", "cube_4cm")
    good = Grasp("panda", [0, 0, 0.105], [np.pi, 0, 0], [0.04])
    deep = Grasp("panda", [0, 0, 0.07], [np.pi, 0, 0], [0.04])  # the gripper's palm 1.6 cm into the cube
    assert filt.placeable(good) and filt.test(good)[0]
    assert not filt.placeable(deep)
    ok, _, info = filt.test(deep)
    assert not ok and info["failure"].startswith("initial penetration")


def test_antipodal_no_candidates_says_what_it_measured():
    from dataset_tools.synth.gripper import no_candidate_reason

    s = AntipodalSampler()
    s.max_width = 0.03  # a gripper that opens 3 cm on a 6 cm cube: every pair is too wide
    assert s.sample(load_asset("cube_6cm"), 4, np.random.default_rng(0), max_tries=64) == []
    why = no_candidate_reason(s.stats, s.max_pair_width)
    assert why.startswith("of 64 rays into the object none met its far side within the 2.4 cm opening")
    assert int(why.split("(")[1].split()[0]) > 0  # ... and some met it wider
