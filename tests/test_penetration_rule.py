"""The initial-penetration rule reads the true depth of the hand's collision shapes in the object's
collision model (mg_env.metrics.penetration.initial_penetration), in every engine; and no trial
starts in collision: the open hand backs off until clear, or the grasp fails "approach blocked"."""
import re

import gymnasium as gym
import numpy as np
import pytest

import mg_env  # noqa: F401
from mg_env import Grasp
from mg_env.hands import get_hand
from mg_env.metrics.geometry import hand_geoms, link_poses
from mg_env.metrics.penetration import initial_penetration
from mg_env.objects import load_asset

DOWN = [np.pi, 0.0, 0.0]  # the hand's +z (its fingers) along the object's -z


def lowest_capsule_point(spec, grasp) -> tuple[float, np.ndarray]:
    """(z, xy) of the lowest point of the hand's capsules, exactly (segment ends minus the radius)."""
    poses = link_poses(spec, grasp.to_vector().astype(np.float64))
    best = (np.inf, None)
    for g in hand_geoms(spec):
        if g.type != "capsule":
            continue
        T = poses[g.link] @ g.pose
        r, h = g.size[:2]
        for end in (T @ [0, 0, h, 1], T @ [0, 0, -h, 1]):
            if end[2] - r < best[0]:
                best = (end[2] - r, end[:2])
    return best


@pytest.mark.parametrize("depth", [0.007, 0.002])
def test_a_fingertip_capsule_reads_its_true_depth(depth):
    """Shadow's open hand, fingers down, its lowest capsule (a fingertip) `depth` below the top face
    of cube_6cm and well inside the face: the true depth of the hand in the box is exactly `depth`."""
    spec, cube = get_hand("shadow"), load_asset("cube_6cm")
    top = float(cube.mesh.bounds[1, 2])
    g = Grasp("shadow", [0, 0, 0.3], DOWN, spec.open_pose)
    z, xy = lowest_capsule_point(spec, g)
    g = Grasp("shadow", g.position + [-xy[0], -xy[1], top - depth - z], DOWN, spec.open_pose)
    assert lowest_capsule_point(spec, g)[0] == pytest.approx(top - depth, abs=1e-6)  # float32 grasp vectors
    assert initial_penetration("shadow", g, cube) == pytest.approx(depth, abs=0.0005)


def test_the_env_judges_that_depth_and_reports_the_engines_own_reading():
    spec = get_hand("shadow")
    env = gym.make("MultiGrasp-Shadow-v0", objects=["cube_6cm"])
    env.reset(options={"object": "cube_6cm"})
    top = float(load_asset("cube_6cm").mesh.bounds[1, 2])
    g = Grasp("shadow", [0, 0, 0.3], DOWN, spec.open_pose)
    z, xy = lowest_capsule_point(spec, g)
    g = Grasp("shadow", g.position + [-xy[0], -xy[1], top - 0.007 - z], DOWN, spec.open_pose)
    _, reward, _, _, info = env.step(g)
    assert reward == 0.0 and re.fullmatch(r"initial penetration (6\.[5-9]|7\.[0-4]) mm > 3\.0 mm", info["failure"])
    assert info["max_penetration"] == pytest.approx(0.007, abs=0.0005)
    assert "engine_penetration" in info  # PhysX's contact separation, for comparison (it reads less)
    env.close()


def test_a_start_inside_the_object_backs_off_and_a_blocked_approach_fails():
    """The Panda's open fingers straddle the cube's top; 5 cm back the palm would still be inside a
    15 cm-tall column, so the start backs off; with no room to back off the grasp fails in words."""
    from mg_env.physics import PhysicsConfig
    from mg_env.protocols import start_distances

    assert start_distances(PhysicsConfig()) == pytest.approx([0.05, 0.10, 0.15])
    env = gym.make("MultiGrasp-Panda-v0", objects=["cylinder_6x12cm"])
    env.reset(options={"object": "cylinder_6x12cm"})
    # approach from below the cylinder's axis, the fingers around its middle: 5 cm back along the
    # approach the gripper is inside the 12 cm cylinder, 10 cm back it is clear
    g = Grasp("panda", [0, 0, -0.105 + 0.03], [0, 0, 0], [0.08])
    _, _, _, _, info = env.step(g)
    assert info["pregrasp_distance"] in (0.10, 0.15), info["pregrasp_distance"]
    blocked = gym.make("MultiGrasp-Panda-v0", objects=["cylinder_6x12cm"], physics={"max_pregrasp_distance": 0.05})
    blocked.reset(options={"object": "cylinder_6x12cm"})
    _, reward, _, _, info = blocked.step(g)
    assert reward == 0.0 and info["pregrasp_distance"] is None
    assert info["failure"] == "approach blocked: the open hand collides with the object at every start up to 5 cm back along the approach axis" or info["failure"].startswith("initial penetration")
    env.close()
    blocked.close()
