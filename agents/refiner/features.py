"""What a refiner sees of a proposed grasp, and how its output changes the grasp.

The refiner corrects a grasp locally, so it looks at the object from the proposed hand: the
object points nearest the hand centre expressed in the proposed wrist frame, and, per finger, the
vector from the finger's closest surface point to the nearest object point (the gap each finger
would have to close), plus the proposal's joints, its penetration into the observed cloud and the
object's size. Everything comes from the env observation and the proposal: never the mesh, never
the physics.

Its output is a residual of ACTION_DIM = 7 numbers in [-1, 1], the same for every hand: a wrist move
(3) and turn (3) in the proposed wrist frame, and one closure along the hand's closing synergy
(`HandSpec.squeeze`, the direction the env squeezes in). Scaled by `RESIDUAL` and applied by
`apply_residual`, so the refined grasp is always valid: within the residual bounds of the proposal,
joints within their limits, wrist within the env's workspace. Why not one residual per joint: with
22 independent joint perturbations, PPO's exploration noise alone broke most proposals that held
(train success of retrieval's proposals ~5 % under the policy's noise against ~15 % without), and
12 K grasps of training did not raise it (run logged in docs/refiner.md).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mg_env.grasp import POSITION_LIMIT, Grasp
from mg_env.hands import get_hand
from mg_env.metrics import points_in_hand_depth_cm

from ..common import hand_centre
from ..fitting import finger_gaps

# The hands one refiner network serves (one output head each); the feature layout pads to the largest.
REFINER_HANDS = ("allegro", "shadow", "panda")
MAX_FINGERS = 5  # Shadow's five; Allegro has 4, the Panda 2 (the rest is masked)
MAX_JOINTS = 22  # Shadow's 22 grasp joints; Allegro 16, Panda 1
ACTION_DIM = 7  # residual length (the vector env's action): wrist move 3 + turn 3 + closure 1
N_LOCAL_POINTS = 256  # object points nearest the hand centre: a max-pooled PointNet is stable by a few hundred
LENGTH_SCALE = 0.1  # m: wrist-frame coordinates are divided by this (hand-sized, so features are O(1))
STATE_DIM = len(REFINER_HANDS) + MAX_JOINTS + 5 * MAX_FINGERS + 1 + 3 + 1


@dataclass(frozen=True)
class ResidualBounds:
    """The largest correction per grasp dimension (residual 1.0 maps to this)."""

    position: float = 0.03  # m per wrist-frame axis: a 2 cm misplacement plus margin; beyond ~3 cm the
    # fingers no longer reach the surface the proposal aimed at (agents.fitting.BACKOFF_MAX): another grasp
    rotation: float = 0.25  # rad per wrist-frame axis (14 deg): re-aims the approach without leaving the part
    closure: float = 0.3  # along HandSpec.squeeze: 0.3 rad per finger joint (twice the env's squeeze), 3 cm of Panda width


RESIDUAL = ResidualBounds()


def residual_bounds(overrides: dict[str, dict[str, float]] | None = None) -> dict[str, ResidualBounds]:
    """One ResidualBounds per refiner hand: RESIDUAL, with `overrides` ({hand: {field: value}}) replacing
    some fields of some hands (e.g. {"panda": {"position": 0.06}}). What a checkpoint stores (config.json)."""
    fields = set(ResidualBounds.__dataclass_fields__)
    out = {h: RESIDUAL for h in REFINER_HANDS}
    for hand, values in (overrides or {}).items():
        if hand not in out:
            raise ValueError(f"residual bounds: hand must be one of {list(REFINER_HANDS)}, got {hand!r}")
        for name, value in values.items():
            if name not in fields:
                raise ValueError(f"residual bounds of {hand}: field must be one of {sorted(fields)}, got {name!r}")
            if not (np.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"residual bounds: {hand}.{name} must be in [0, 1] (m or rad), got {value}")
        out[hand] = ResidualBounds(**{**asdict(out[hand]), **{k: float(v) for k, v in values.items()}})
    return out


def parse_bounds(items: list[str]) -> dict[str, dict[str, float]]:
    """["panda.position=0.06", ...] (the command line's HAND.FIELD=VALUE) -> {"panda": {"position": 0.06}}."""
    out: dict[str, dict[str, float]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        hand, dot, name = key.partition(".")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or not dot or number is None:
            raise ValueError(f"residual bound {item!r}: write HAND.FIELD=VALUE, e.g. panda.position=0.06")
        out.setdefault(hand, {})[name] = number
    residual_bounds(out)  # validated here, where the command line is still in view
    return out


def hand_index(hand: str) -> int:
    hand = get_hand(hand).name
    if hand not in REFINER_HANDS:
        raise ValueError(f"the refiner serves hands {list(REFINER_HANDS)}, not {hand!r}")
    return REFINER_HANDS.index(hand)


def apply_residual(grasp: Grasp, residual: np.ndarray, bounds: ResidualBounds = RESIDUAL) -> Grasp:
    """`grasp` corrected by `residual` (ACTION_DIM values in [-1, 1], clipped): wrist moved and turned
    in its own frame, fingers closed (> 0) or opened along the squeeze synergy, all within bounds."""
    spec = grasp.spec
    a = np.asarray(residual, dtype=np.float64).reshape(-1)
    if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
        raise ValueError(f"residual: need {ACTION_DIM} finite values (wrist move 3, turn 3, closure 1), "
                         f"got shape {a.shape}")
    a = np.clip(a, -1.0, 1.0)
    R = Rotation.from_rotvec(grasp.rotation)
    position = np.clip(grasp.position + R.apply(bounds.position * a[:3]), -POSITION_LIMIT, POSITION_LIMIT)
    rotation = (R * Rotation.from_rotvec(bounds.rotation * a[3:6])).as_rotvec()  # norm <= pi
    joints = spec.closed_pose(grasp.joints, bounds.closure * a[6])  # clipped to the joint limits
    return Grasp(spec.name, position, rotation, joints)


def refiner_features(obs: dict, grasp: Grasp) -> dict[str, np.ndarray]:
    """{"points": (N_LOCAL_POINTS, 3), "state": (STATE_DIM,)} float32 for one proposal (module doc)."""
    spec = grasp.spec
    pts = np.asarray(obs["points"], dtype=np.float64)
    T = grasp.to_matrix()
    R, p = T[:3, :3], T[:3, 3]
    centre = p + R @ np.asarray(hand_centre(spec.name))
    tree = cKDTree(pts)
    _, near = tree.query(centre, k=min(N_LOCAL_POINTS, len(pts)))
    local = ((pts[np.atleast_1d(near)] - centre) @ R) / LENGTH_SCALE  # wrist-frame axes, hand centre origin

    poses = spec.link_poses(T, grasp.joints)
    fingers = np.zeros((MAX_FINGERS, 5))
    for k, near in enumerate(finger_gaps(spec, poses, tree)[:MAX_FINGERS]):
        if near is not None:
            point, i, dist = near
            fingers[k] = [*((pts[i] - point) @ R / LENGTH_SCALE), dist / LENGTH_SCALE, 1.0]

    lim = spec.joint_limits
    joints = np.zeros(MAX_JOINTS)
    joints[: spec.n_joints] = 2.0 * (grasp.joints - lim[:, 0]) / np.maximum(lim[:, 1] - lim[:, 0], 1e-9) - 1.0
    onehot = np.eye(len(REFINER_HANDS))[hand_index(spec.name)]
    depth = points_in_hand_depth_cm(spec, poses, pts)  # cm, ~0-3
    to_centroid = (pts.mean(0) - centre) @ R / LENGTH_SCALE
    scale = float(np.asarray(obs["scale"]).reshape(-1)[0]) / LENGTH_SCALE
    state = np.concatenate([onehot, joints, fingers.reshape(-1), [depth], to_centroid, [scale]])
    return {"points": local.astype(np.float32), "state": state.astype(np.float32)}
