"""The robust verdict: the same trial under K seeded perturbations, its fraction held."""
import gymnasium as gym
import pytest

import mg_env  # noqa: F401
from mg_env.reference_grasps import far_away, good_grasps
from mg_env.robust import perturbations, robust_verdict


def test_k2_on_a_primitive_holds_the_reference_and_not_a_far_grasp_and_restores_the_env():
    obj, g = good_grasps()["panda"]
    env = gym.make("MultiGrasp-Panda-v0", objects=[obj], metrics=None)
    env.reset(options={"object": obj})
    before = env.step(g)[4]
    r = robust_verdict(env, g, k=2, seed=0)
    assert r["k"] == 2 and r["held"] == [True, True] and r["robustness"] == 1.0
    assert robust_verdict(env, far_away(g), k=2)["robustness"] == 0.0
    stop = robust_verdict(env, far_away(g), k=2, stop_on_failure=True)
    assert len(stop["held"]) == 1 and stop["robustness"] == 0.0  # the all-or-nothing filter stops early
    assert env.step(g)[4] == before  # physics and object restored: the plain step is unchanged
    env.close()


def test_perturbations_are_seeded_and_within_their_bounds():
    from mg_env.physics import ROBUST_FRICTION, ROBUST_MASS, ROBUST_POSITION

    a, b = perturbations(8, seed=3), perturbations(8, seed=3)
    assert all((x["offset"] == y["offset"]).all() and x["mass"] == y["mass"] for x, y in zip(a, b))
    assert all(abs(p["offset"]).max() <= ROBUST_POSITION and abs(p["friction"] - 1) <= ROBUST_FRICTION
               and abs(p["mass"] - 1) <= ROBUST_MASS for p in a)
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        robust_verdict(None, None, k=0)
