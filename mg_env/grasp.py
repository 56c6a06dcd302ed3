"""The `Grasp`: the one action of every mg_env env, and the one record of every dataset row.

A grasp is a hand name, the wrist pose in the OBJECT frame (position in metres, rotation as an
axis-angle vector in radians) and the joint values in the hand's canonical order
(`HandSpec.joint_names`). As a vector: [x, y, z, rx, ry, rz, q_1 .. q_n], length 6 + n_joints
(Allegro 22, Shadow 28, Panda 7).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .hands import HandSpec, get_hand

# Where a wrist may be, relative to the object centre. Generous for 3-30 cm objects.
POSITION_LIMIT = 0.5  # m, per axis
# Axis-angle components: a rotation vector of norm <= pi reaches every rotation (the action space's range).
ROTATION_LIMIT = np.pi + 1e-6  # rad, per component (float32 rounding of pi allowed)
# How far a given rotation matrix may be from orthonormal: float32 matrices round-trip at ~1e-7.
ROTATION_TOLERANCE = 1e-5
# The judge's resolution: every grasp is judged as its float32 vector (the action space's dtype) rounded to
# 5 decimals, 0.01 mm and 1e-5 rad, far below anything physical. Without it a float32 and a float64 copy of
# one grasp (1e-8 apart) got different verdicts near a threshold (24 of 90 real test samples for one agent);
# float32 keeps ~7 digits, so both copies round to the same numbers. The dataset stores these numbers.
DECIMALS = 5


def _real_array(value, field: str, flat: bool = True) -> np.ndarray:
    """`value` as float64, refusing what is not real numbers (strings, complex, objects) with TypeError."""
    if np.ma.isMaskedArray(value):  # np.asarray would drop the mask and use the hidden values
        if np.ma.getmaskarray(value).any():
            raise ValueError(f"{field} has masked (missing) values at {np.flatnonzero(np.ma.getmaskarray(value)).tolist()}")
        value = np.ma.getdata(value)
    try:
        arr = np.asarray(value)
    except Exception as e:  # ragged nested lists and the like
        raise TypeError(f"{field} must be an array of real numbers: {e}") from None
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{field} must hold real numbers, got dtype {arr.dtype} ({type(value).__name__})")
    arr = arr.astype(np.float64)
    return arr.reshape(-1) if flat else arr


@dataclass
class Grasp:
    hand: str
    position: np.ndarray  # (3,) m, object frame
    rotation: np.ndarray  # (3,) axis-angle, rad, object frame
    joints: np.ndarray  # (n_joints,) canonical order

    def __post_init__(self) -> None:
        self.hand = get_hand(self.hand).name
        self.position = _real_array(self.position, "grasp.position")
        self.rotation = _real_array(self.rotation, "grasp.rotation")
        self.joints = _real_array(self.joints, "grasp.joints")

    def __eq__(self, other: object) -> bool:
        """Same hand and the same values (a plain dataclass `==` would compare arrays ambiguously)."""
        if not isinstance(other, Grasp):
            return NotImplemented
        return self.hand == other.hand and all(
            a.shape == b.shape and np.array_equal(a, b) for a, b in
            ((self.position, other.position), (self.rotation, other.rotation), (self.joints, other.joints)))

    __hash__ = None  # mutable arrays: not hashable

    @property
    def spec(self) -> HandSpec:
        return get_hand(self.hand)

    # --- vectors ---------------------------------------------------------------------------
    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.position, self.rotation, self.joints]).astype(np.float32)

    @classmethod
    def from_vector(cls, hand: str | HandSpec, v) -> "Grasp":
        spec = get_hand(hand)
        v = _real_array(v, "grasp vector", flat=False)
        if v.ndim != 1 or v.shape[0] != spec.grasp_dim:
            raise ValueError(
                f"grasp vector for hand {spec.name!r} must have length {spec.grasp_dim} "
                f"(6 wrist + {spec.n_joints} joints), got shape {tuple(v.shape)}"
            )
        return cls(spec.name, v[:3], v[3:6], v[6:])

    def rounded(self) -> "Grasp":
        """The grasp as the judge sees it: its float32 vector rounded to DECIMALS (see there)."""
        return Grasp.from_vector(self.hand, np.round(self.to_vector().astype(np.float64), DECIMALS))

    # --- matrices --------------------------------------------------------------------------
    def to_matrix(self) -> np.ndarray:
        """4x4 wrist pose in the object frame."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(self.rotation).as_matrix()
        T[:3, 3] = self.position
        return T

    @classmethod
    def from_matrix(cls, hand: str | HandSpec, T, joints) -> "Grasp":
        T = _real_array(T, "wrist pose matrix", flat=False)
        if T.shape != (4, 4):
            raise ValueError(f"wrist pose matrix must be 4x4, got shape {T.shape}")
        R = T[:3, :3]
        if not np.all(np.isfinite(T)) or np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE \
                or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > ROTATION_TOLERANCE:
            raise ValueError("wrist pose matrix must be a rigid transform: its 3x3 block a rotation (orthonormal, "
                             f"det +1, to {ROTATION_TOLERANCE:g}) and its last row [0, 0, 0, 1]")
        return cls(get_hand(hand).name, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec(), joints)

    # --- checking --------------------------------------------------------------------------
    def validated(self, strict: bool = False) -> tuple["Grasp", list[str]]:
        """A checked copy, `rounded` (as the judge sees it), with joints clipped to their limits, and the
        names of clipped joints.

        Raises ValueError naming the field and the allowed range for anything that must not
        reach the physics engine: wrong lengths, NaN / inf, a wrist beyond +-POSITION_LIMIT, and
        (with `strict=True`) joints outside their limits.
        """
        spec = self.spec
        for name, arr, n in (("position", self.position, 3), ("rotation", self.rotation, 3),
                             ("joints", self.joints, spec.n_joints)):
            if arr.shape != (n,):
                raise ValueError(f"grasp.{name} for hand {spec.name!r} must have {n} values, got {arr.shape[0]}")
            if not np.all(np.isfinite(arr)):
                bad = [i for i in range(n) if not np.isfinite(arr[i])]
                raise ValueError(f"grasp.{name} has non-finite values (NaN/inf) at indices {bad}; all must be finite")
        g = self.rounded()
        if np.any(np.abs(g.rotation) > ROTATION_LIMIT):
            raise ValueError(
                f"grasp.rotation {np.round(g.rotation, 4).tolist()} is outside the allowed range "
                f"[-pi, pi] rad per component (axis-angle vector, object frame)"
            )
        if np.any(np.abs(g.position) > POSITION_LIMIT):
            raise ValueError(
                f"grasp.position {np.round(g.position, 4).tolist()} is outside the allowed range "
                f"[-{POSITION_LIMIT}, {POSITION_LIMIT}] m per axis (object frame)"
            )
        lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
        tol = 0.5 * 10.0 ** -DECIMALS + 1e-9  # a joint at its limit may round past it by half the last decimal
        outside = [i for i in range(spec.n_joints) if not lo[i] - tol <= g.joints[i] <= hi[i] + tol]
        if outside and strict:
            i = outside[0]
            raise ValueError(
                f"grasp.joints[{i}] ({spec.joint_names[i]}) = {g.joints[i]:.4f} is outside its limits "
                f"[{lo[i]:.4f}, {hi[i]:.4f}]" + (f" (and {len(outside) - 1} more)" if len(outside) > 1 else "")
            )
        clipped = Grasp(spec.name, g.position.copy(), g.rotation.copy(), np.clip(g.joints, lo, hi))
        return clipped, [spec.joint_names[i] for i in outside]


def as_grasp(action, hand: str | HandSpec) -> Grasp:
    """Accept a `Grasp` or a vector for `hand`; reject a grasp for another hand."""
    spec = get_hand(hand)
    if isinstance(action, Grasp):
        if action.hand != spec.name:
            raise ValueError(f"grasp.hand is {action.hand!r} but this env's hand is {spec.name!r}")
        return action
    return Grasp.from_vector(spec, action)
