"""Hand-written reference grasps (object frame, metres): the demo, the tests and the benchmark use them.

Each hand has one grasp that should lift its object and three ways to spoil it that must fail.
"""
import numpy as np
from scipy.spatial.transform import Rotation

from mg_env import Grasp, get_hand

# Panda: fingers (+z of panda_hand) pointing down; fingertip pads ~0.105 m below the wrist.
_DOWN = Rotation.from_euler("x", 180, degrees=True).as_rotvec()
# Allegro: palm (+x of base_link) faces -x, fingers (+z) run along +y, around a vertical cylinder.
_ALLEGRO_SIDE = Rotation.from_matrix(np.column_stack([[-1, 0, 0], [0, 0, 1], [0, 1, 0]])).as_rotvec()
# Shadow: palm (-y of the wrist) faces -x, fingers (+z) run along +y.
_SHADOW_SIDE = Rotation.from_matrix(np.column_stack([[0, 0, 1], [1, 0, 0], [0, 1, 0]])).as_rotvec()


def good_grasps() -> dict[str, tuple[str, Grasp]]:
    """hand -> (object id, grasp that should lift the object)."""
    shadow_q = [0, 0.9, 0.54, 0.54] * 3 + [0, 0, 0.9, 0.54, 0.54] + [0.0, 0.4, 0.0, 0.3, -0.3]
    return {
        "panda": ("cube_4cm", panda_top_down(0.04)),
        "allegro": ("cylinder_6x12cm", Grasp("allegro", [0.045, 0.03, 0.0], _ALLEGRO_SIDE,
                                             [0, 1.1, 1.1, 1.1] * 3 + [1.2, 0.6, 0.5, 0.5])),
        "shadow": ("cylinder_6x12cm", Grasp("shadow", [0.05, -0.12, 0.0], _SHADOW_SIDE, shadow_q)),
    }


def panda_top_down(width: float) -> Grasp:
    """Panda gripper from above, finger pads level with the object centre, `width` open."""
    return Grasp("panda", [0.0, 0.0, 0.105], _DOWN, [width])


def far_away(g: Grasp) -> Grasp:
    """The same grasp with the hand 30 cm away from the object."""
    return Grasp(g.hand, g.position + np.array([0.3, 0.0, 0.0]), g.rotation, g.joints)


def open_hand(g: Grasp) -> Grasp:
    """The same wrist pose with the hand open: nothing closes around the object."""
    spec = get_hand(g.hand)
    lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
    return Grasp(g.hand, g.position, g.rotation, np.clip(np.asarray(spec.open_pose), lo, hi))


def wrist_inside(g: Grasp) -> Grasp:
    """The wrist at the object centre: the hand starts deep inside the object."""
    return Grasp(g.hand, np.zeros(3), g.rotation, g.joints)


SPOILERS = {"30 cm away": far_away, "open hand": open_hand, "wrist inside": wrist_inside}
