"""The engine registry (mg_env.engines) and each engine's own parameters set through gymnasium.make."""
import gymnasium as gym
import mujoco
import pytest

import mg_env  # noqa: F401  (registers the ids)
from mg_env.engines import ENGINES, Scene, get_engine
from mg_env.engines.mujoco import MujocoConfig, MujocoScene
from mg_env.engines.physx import GraspScene
from mg_env.hands import HANDS

ID = "MultiGrasp-Panda-v0"


def test_registry_lists_both_engines():
    assert list(ENGINES) == ["physx", "mujoco"]
    assert get_engine("physx") is GraspScene
    assert get_engine("mujoco") is MujocoScene


@pytest.mark.parametrize("name", ["physx", "mujoco"])
def test_each_engine_implements_the_scene_interface(name):
    scene = get_engine(name)(HANDS["panda"], None)
    try:
        assert isinstance(scene, Scene)
    finally:
        scene.close()


def test_unknown_engine_is_a_clear_error():
    with pytest.raises(ValueError, match=r"engine 'bullet' is not one of \('physx', 'mujoco'\)"):
        get_engine("bullet")
    with pytest.raises(ValueError, match="'bullet' is not one of"):
        gym.make(ID, engine="bullet")


def test_mujoco_config_set_through_gym_make_reaches_the_engine():
    env = gym.make(ID, engine="mujoco", engine_config={"cone": "pyramidal", "sim_hz": 480, "solref": [0.015, 1]})
    try:
        scene = env.unwrapped.sim
        assert scene.config == MujocoConfig(cone="pyramidal", sim_hz=480, solref=(0.015, 1))
        assert scene.model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
        assert scene.model.opt.timestep == pytest.approx(1 / 480)
        assert scene.substeps == 8  # 480 Hz / control_hz 60
        assert list(scene.model.geom_solref[0]) == [0.015, 1.0]
    finally:
        env.close()


@pytest.mark.parametrize("config, message", [
    ({"cone": "cubic"}, r"MujocoConfig.cone must be one of \('pyramidal', 'elliptic'\), got 'cubic'"),
    ({"noslip_iterations": 2.5}, "MujocoConfig.noslip_iterations must be an integer >= 0, got 2.5"),
    ({"impratio": 0.5}, "MujocoConfig.impratio must be a number >= 1, got 0.5"),
    ({"solimp": (0.9, 0.95, 0.001)}, "MujocoConfig.solimp must be five numbers"),
    ({"multiccd": "yes"}, "MujocoConfig.multiccd must be True or False"),
    ({"arena_mb": 0}, r"MujocoConfig.arena_mb must be an integer in \[1, 4096\] \(MB\), got 0"),
    ({"sim_hz": 250}, "MujocoConfig.sim_hz=250 must be a multiple of PhysicsConfig.control_hz"),
    ({"timestep": 0.001}, r"unknown parameter\(s\) \['timestep'\]; allowed: \["),
])
def test_bad_mujoco_config_through_gym_make_names_the_field(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ID, engine="mujoco", engine_config=config)


def test_mujoco_gets_the_arena_it_is_given():
    env = gym.make(ID, engine="mujoco", engine_config={"arena_mb": 32})
    try:
        env.reset(seed=0)
        assert env.unwrapped.sim.model.narena == 32 << 20
    finally:
        env.close()


def test_physx_takes_no_engine_config():
    """PhysX's parameters are all in physics=: an engine_config for it is a mistake, not ignored."""
    with pytest.raises(ValueError, match="engine 'physx' takes no engine_config.*physics="):
        gym.make(ID, engine_config={"cone": "pyramidal"})
