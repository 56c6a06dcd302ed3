"""A fourth hand is a new HandSpec and nothing else: ManiSkill's Ability hand, declared here."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mg_env
from mg_env import Grasp, HandSpec
from mg_env.hands import DriveGains, package_dir, register_hand
from mg_env.hands.kinematics import load_urdf

_URDF = "assets/robots/ability_hand/ability_hand_right.urdf"
_FINGERS = ("thumb", "index", "middle", "ring", "pinky")

ABILITY = HandSpec(
    name="ability",
    title="Ability Hand",
    model=f"mani-skill: {_URDF}",
    load_tree=lambda: load_urdf(package_dir("mani_skill") / _URDF),
    # The URDF couples q2 to q1 with a mimic tag that has an offset; this spec drives both freely.
    joint_names=tuple(f"{f}_q{i}" for f in _FINGERS for i in (1, 2)),
    open_pose=(0.0,) * 10,
    squeeze=(-1, 1) + (1, 1) * 4,
    fingers={"thumb": ("thumb_L1", "thumb_L2"), "index": ("index_L1", "index_L2"),
             "middle": ("middle_L1", "middle_L2"), "ring": ("ring_L1", "ring_L2"),
             "little": ("pinky_L1", "pinky_L2")},
    palm_links=("base", "thumb_base"),
    approach=(0.0, 0.0, 1.0),
    drive=DriveGains(stiffness=300.0, damping=10.0, force_limit=10.0),
)


def test_fourth_hand_is_just_a_spec():
    register_hand(ABILITY)
    ids = mg_env.register_envs(hands=["ability"], objects=["cube_6cm"])
    assert "MultiGrasp-Ability-v0" in ids and "MultiGrasp-Ability-cube_6cm-v0" in ids
    env = gym.make("MultiGrasp-Ability-cube_6cm-v0")
    assert env.action_space.shape == (16,)
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    far = Grasp("ability", [0.3, 0.0, 0.0], [0.0, 0.0, 0.0], np.zeros(10))
    _, reward, _, _, info = env.step(far)
    assert reward == 0.0 and info["n_contacts"] == 0


@pytest.mark.slow
def test_fourth_hand_gets_accepted_grasps_without_synthesis_code():
    """The Ability hand has no synthesis code of its own: `HandSpec.generator` picks the energy
    optimiser, contact candidates are derived from its collision geometry, and the physics judge
    (env.step, the default hold test) accepts some of its grasps on a primitive."""
    import torch

    from dataset_tools.synth.filter import PhysicsFilter
    from dataset_tools.synth.generate import generate
    from mg_env.objects import load_asset

    torch.set_num_threads(1)
    register_hand(ABILITY)
    assert ABILITY.generator == "dexopt"
    filt = PhysicsFilter("ability", "cylinder_6x12cm")
    gen = generate(load_asset("cylinder_6x12cm"), "ability", 1, np.random.default_rng(0), filt)
    assert len(gen.kept) == 1 and filt.n_kept == 1 and gen.report["generator"] == "dexopt"
    g, info, _ = gen.kept[0]
    assert g.hand == "ability" and info["success"] and len(info["fingers_in_contact"]) >= 2
    # and a hand posed away from the object is not accepted by the same judge
    far = Grasp("ability", g.position + [0.3, 0.0, 0.0], g.rotation, g.joints)
    assert not filt.test(far)[0]
