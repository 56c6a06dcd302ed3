"""Every physical parameter of a grasp trial, in one place, with the value chosen and why.

`PhysicsConfig()` is the default; pass `physics=PhysicsConfig(...)` (or a dict of overrides) to
`gymnasium.make(...)` to change it. Hand drive gains live in each `HandSpec.drive`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


@dataclass(frozen=True)
class PhysicsConfig:
    # --- rates ---
    sim_hz: float = 240.0  # PhysX step. 240 Hz keeps 1-2 cm fingers from tunnelling through 4 cm
    #                        objects while closing; 120 Hz was measured to eject thin objects more often.
    control_hz: float = 60.0  # drive targets are updated every sim_hz / control_hz = 4 steps
    solver_position_iterations: int = 12  # PhysX default 4 lets stiff grasps creep; 12 holds
    solver_velocity_iterations: int = 1

    # --- materials ---
    friction: float = 1.0  # static = dynamic; rubber-on-plastic order of magnitude (DexGraspNet uses 3)
    restitution: float = 0.0  # grasps should not bounce
    contact_offset: float = 0.002  # m, PhysX starts generating contacts 2 mm before touching
    rest_offset: float = 0.0

    # --- object ---
    object_height: float = 0.5  # m, object centre height above the ground at the start: the hand
    #                             never meets the ground, which is only there to catch dropped objects
    object_max_mass: float = 1.0  # kg, sanity clamp on density * volume

    # --- hand wrist (floating base: 3 prismatic + 3 revolute virtual joints) ---
    wrist_stiffness: float = 2e4  # N/m and Nm/rad: a 1 kg object moves the wrist < 1 mm
    wrist_damping: float = 2e2
    wrist_force_limit: float = 1e3

    # --- protocol "lift" (seconds) ---
    pregrasp_distance: float = 0.05  # m, the hand starts this far back along its approach axis
    approach_time: float = 0.15
    close_time: float = 0.25  # finger targets ramp from open to the grasp (a step target ejects objects)
    squeeze_time: float = 0.10
    squeeze_amount: float = 0.15  # rad past the grasp in the closing direction (m for the gripper: x0.1)
    lift_height: float = 0.20  # m
    lift_time: float = 0.35
    hold_time: float = 0.25

    # --- protocol "six_directions" (DexGraspNet-style) ---
    direction_time: float = 0.5  # s of gravity along each of +-x, +-y, +-z
    direction_max_drift: float = 0.02  # m the object may move relative to the hand per direction

    # --- success thresholds ---
    success_min_lift: float = 0.10  # m the object must rise (half the wrist lift)
    success_max_drift: float = 0.04  # m the object may move relative to the hand after closing
    success_max_penetration: float = 0.01  # m of initial hand-object penetration at the grasp pose
    #                                        (DexGraspBench: deeper than 1 cm is a failure)

    @property
    def substeps(self) -> int:
        return max(1, int(round(self.sim_hz / self.control_hz)))

    def steps(self, seconds: float) -> int:
        """Control steps for a phase of `seconds`."""
        return max(1, int(round(seconds * self.control_hz)))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def make(cls, value: "PhysicsConfig | dict | None") -> "PhysicsConfig":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        known = {f.name for f in fields(cls)}
        bad = set(value) - known
        if bad:
            raise ValueError(f"physics: unknown parameter(s) {sorted(bad)}; allowed: {sorted(known)}")
        return replace(cls(), **value)
