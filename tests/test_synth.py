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
