"""Hand-written reference grasps (object frame, metres): the demo, the tests and the benchmark use them.

Each hand has one grasp that should lift its object and three ways to spoil it that must fail.
"""
import itertools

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
    """hand -> (object id, grasp that should hold its object under the default "hold" test).

    The dexterous grasps wrap a vertical cylinder. Their joints were found by closing each finger
    from the open pose until it is within 1 mm of the cylinder's collision hull (PhysX probe), so
    they start at contact, not inside: initial penetration <= 1 mm, below the 3 mm rule.
    """
    shadow_q = [0.0, 0.876, 0.526, 0.526, 0.0, 0.899, 0.539, 0.539, 0.0, 0.875, 0.525, 0.525,
                0.0, 0.0, 0.719, 0.431, 0.431, 0.0, 0.341, 0.0, 0.256, -0.256]
    allegro_q = [0.0, 1.0227, 1.0227, 1.0227, 0.0, 1.0312, 1.0312, 1.0312, 0.0, 1.0227, 1.0227, 1.0227,
                 1.193, 0.5953, 0.4961, 0.4961]
    return {
        "panda": ("cube_4cm", panda_top_down(0.04)),
        "allegro": ("cylinder_6x12cm", Grasp("allegro", [0.045, 0.02, 0.0], _ALLEGRO_SIDE, allegro_q)),
        "shadow": ("cylinder_6x12cm", Grasp("shadow", [0.05, -0.12, 0.0], _SHADOW_SIDE, shadow_q)),
    }


def rotated_about_z(g: Grasp, angle: float) -> Grasp:
    """The same grasp turned by `angle` (rad) about the object's z axis (the cylinder's axis)."""
    R = np.eye(4)
    R[:3, :3] = Rotation.from_euler("z", angle).as_matrix()
    return Grasp.from_matrix(g.hand, R @ g.to_matrix(), g.joints)


def palm_up_carry(hand: str, offset: tuple[float, float] = (0.0, 0.0), below: float = 0.0) -> Grasp:
    """An OPEN hand under the object with its palm facing up (world +z), the wrist `below` m under
    the object's lowest point plus the palm's own thickness, shifted by `offset` (x, y) in the object
    frame: the object merely rests on the palm (or between open gripper fingers). Must fail."""
    spec = get_hand(hand)
    a = np.asarray(spec.approach, dtype=np.float64)
    R = Rotation.align_vectors([[0, 0, 1]], [a])[0].as_matrix()  # approach axis (palm normal) -> +z
    lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
    q = np.clip(np.asarray(spec.open_pose), lo, hi)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [offset[0], offset[1], -below]
    return Grasp.from_matrix(hand, T, q)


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


OFFSETS = list(itertools.product((-0.015, 0.0, 0.015), repeat=2))
GAPS = (0.005, 0.01, 0.02)  # m below touching


def touching_depth(env, offset) -> float:
    """The smallest `below` at which the open palm-up hand is no deeper than 1 mm in the object."""
    from .protocols import Trial, probe_placed

    s = env.sim
    lo, hi = -0.05, 0.30  # wrist height range below the object centre, m
    for _ in range(14):
        mid = (lo + hi) / 2
        s.reset()
        _, pen = probe_placed(Trial(s, s.spec, s.physics, palm_up_carry(env.spec_hand.name, offset, mid)))
        lo, hi = (mid, hi) if pen > 0.001 else (lo, mid)
    return hi


def carry_grasps(hand: str, obj: str) -> list[Grasp]:
    """27 open-palm carries under `obj` (3 x 3 wrist offsets x 3 gaps below touching). All must fail."""
    from .envs.grasp_env import MultiGraspEnv

    env = MultiGraspEnv(hand=hand, objects=[obj], metrics=None)
    env.reset(seed=0)
    out = []
    for off in OFFSETS:
        d = touching_depth(env, off)
        out += [palm_up_carry(hand, off, d + gap) for gap in GAPS]
    return out


SPOILERS = {"30 cm away": far_away, "open hand": open_hand, "wrist inside": wrist_inside}
