"""Bad input to the core gets a clear error naming the field and what is allowed, never a hang, a
crash deep in PhysX or a silent misreading (one test per class of defect)."""
import pickle

import gymnasium as gym
import numpy as np
import pytest

import mg_env  # noqa: F401  (registers the envs)
from mg_env import Grasp
from mg_env.hands import get_hand
from mg_env.physics import PhysicsConfig


@pytest.mark.parametrize("override, match", [
    ({"sim_hz": 1e9}, r"physics.sim_hz must be > 0.0 and <= 2000"),                # would hang a step
    ({"max_initial_penetration": 1e9}, r"max_initial_penetration must be >= 0.0 and <= 0.02"),
    ({"solver_position_iterations": 2.5}, r"solver_position_iterations must be a whole number"),
    ({"friction": float("nan")}, r"physics.friction must be a finite number"),
    ({"restitution": 2.0}, r"restitution must be >= 0.0 and <= 1.0"),
])
def test_physics_values_have_ranges(override, match):
    with pytest.raises(ValueError, match=match):
        PhysicsConfig.make(override)


def test_physics_accepts_numpy_numbers_as_plain_ones():
    cfg = PhysicsConfig.make({"friction": np.float32(0.5), "solver_position_iterations": np.int64(8)})
    assert cfg.friction == 0.5 and type(cfg.friction) is float and type(cfg.solver_position_iterations) is int


def test_env_arguments_are_checked_where_given():
    with pytest.raises(TypeError, match="strict must be True or False, got 'no'"):
        gym.make("MultiGrasp-Panda-v0", strict="no")
    with pytest.raises(ValueError, match=r"n_points must be an integer in \[1, 65536\], got 0"):
        gym.make("MultiGrasp-Panda-v0", n_points=0)
    env = gym.make("MultiGrasp-Panda-v0", objects="cube_4cm")  # one id, not its letters
    assert env.unwrapped.objects == ["cube_4cm"]
    with pytest.raises(TypeError, match="cannot be pickled.*make_vec"):
        pickle.dumps(env.unwrapped)
    env.close()
    for hand in ("allegro", "shadow", "panda"):  # a hand spec pickles (worker processes take one)
        assert pickle.loads(pickle.dumps(get_hand(hand))).name == hand


def test_a_grasp_refuses_what_is_not_a_pose_and_compares_by_value():
    with pytest.raises(ValueError, match="must be a rigid transform"):
        Grasp.from_matrix("panda", np.diag([2.0, 2.0, 2.0, 1.0]), [0.04])
    with pytest.raises(ValueError, match="must be a rigid transform"):
        Grasp.from_matrix("panda", np.diag([1.0, 1.0, -1.0, 1.0]), [0.04])  # a reflection
    with pytest.raises(ValueError, match=r"grasp.position has masked \(missing\) values at \[1\]"):
        Grasp("panda", np.ma.masked_array([0.0, 0.0, 0.1], mask=[0, 1, 0]), [0, 0, 0], [0.04])
    a = Grasp("panda", [0, 0, 0.1], [0, 0, 0], [0.04])
    assert a == Grasp.from_matrix("panda", a.to_matrix(), [0.04])
    assert a != Grasp("panda", [0, 0, 0.2], [0, 0, 0], [0.04])
    assert a != Grasp("allegro", [0, 0, 0.1], [0, 0, 0], get_hand("allegro").open_pose)
