"""Every physical parameter of a grasp trial, in one place, with the value chosen and why.

`PhysicsConfig()` is the default; pass `physics=PhysicsConfig(...)` (or a dict of overrides) to
`gymnasium.make(...)` to change it. Hand drive gains live in each `HandSpec.drive`.

The default test (protocol "hold") credits holding only: after the hand closes on the floating
object, a load of the object's weight pulls it along six directions of the HAND frame in turn
(out of the palm first), each from the same closed state; the object must stay in the hand in all
six. Why, measured (docs/physics.md, "Choosing the default test"):
- the old default "lift" (world-up lift) credited 45 of 54 palm-up open-hand Allegro carries
  (Shadow 9, Panda 11; `bench/carries.py`); "hold" rejects all 162;
- "hold" costs 1.5-2x the old lift per successful trial in CPU time (Allegro 83 ms against 49 ms,
  `bench/step.py`); a failed candidate stops at its first failed direction.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, fields, replace

GRAVITY = 9.81  # m/s^2; the protocols apply every load, gravity included, as a force on the object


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

    # --- contacts (every shape: hand links, object hulls, ground) ---
    contact_offset: float = 0.002  # m, PhysX generates contacts when shapes are closer than the sum of
    #                                their offsets (4 mm): enough look-ahead at 240 Hz, set on EVERY shape
    #                                (SAPIEN's default of 1 cm on hand shapes reported "contacts" 12 mm away)
    rest_offset: float = 0.0  # shapes rest exactly on their surfaces
    touch_distance: float = 0.001  # m, a hand link TOUCHES the object when PhysX's separation of the pair
    #                                is at most 1 mm; reported pairs farther apart do not count
    max_initial_penetration: float = 0.003  # m, the ONE initial-penetration rule of the env and the dataset:
    #                                         a grasp whose hand, placed at the grasp pose, is deeper than 3 mm
    #                                         in the object's collision hulls fails (DexGraspBench allows 1 cm;
    #                                         DexGraspNet 1 mm with exact SDFs; CoACD hulls bulge ~1-2 mm
    #                                         over the mesh, so 1 mm would reject true surface contacts)

    # --- object ---
    object_height: float = 0.5  # m, object centre height above the ground at the start: the hand
    #                             never meets the ground, which is only there to catch dropped objects
    #                             The object has its REAL mass (density x volume, no clamp): the hand's
    #                             drive limits decide whether it can hold it. That is the test.

    # --- hand wrist (floating base: 3 prismatic + 3 revolute virtual joints) ---
    wrist_stiffness: float = 2e4  # N/m and Nm/rad: a 1 kg object moves the wrist < 1 mm
    wrist_damping: float = 2e2
    wrist_force_limit: float = 1e3

    # --- approach and closing (every protocol) ---
    pregrasp_distance: float = 0.05  # m, the hand starts this far back along its approach axis ...
    max_pregrasp_distance: float = 0.15  # m ... or, where the open hand would start inside the object there,
    #                                      farther back in steps of pregrasp_distance up to this (a kettle's
    #                                      body reached 3.9 cm past a 5 cm pre-grasp; 15 cm clears 30 cm objects)
    approach_clearance: float = 0.0  # m, the open hand at the start may be at most this deep in the object:
    #                                  none (a start in collision shoves the object before the grasp begins)
    approach_time: float = 0.15  # s
    close_time: float = 0.25  # s, finger targets ramp from open to the grasp (a step target ejects objects)
    squeeze_time: float = 0.10  # s
    squeeze_amount: float = 0.15  # rad past the grasp in the closing direction (m for the gripper: x0.1)

    # --- protocol "hold" (default): loads along six hand-frame directions ---
    load_g: float = 1.0  # load magnitude, in object weights (1 = gravity, as DexGraspNet's six directions)
    load_time: float = 0.3  # s per direction; an object the hand does not hold leaves 2 cm in 0.07 s at 1 g
    load_max_drift: float = 0.02  # m the object may move relative to the hand under each load
    load_max_rotation: float = 0.35  # rad (20 deg) the object may turn relative to the hand under each load
    #                                 (DexGraspBench 15 deg, Get a Grip 45 deg)
    # A load ends early once the object has settled in the hand: for load_calm_time it has moved slower than
    # load_settle_speed and turned slower than load_settle_spin, and at those rates it could not reach
    # load_max_drift / load_max_rotation by the end of load_time. The loads are ~70 % of a trial's steps and
    # half of them settle within 0.1 s. On 540 recorded trials (the golden set and 240 v2 train grasps, every
    # direction) this exit gave the full load's verdict in every direction (docs/physics.md, "Where a trial's
    # time goes"). load_settle_speed = 0 turns the exit off (the full load_time, as before).
    load_settle_speed: float = 0.003  # m/s: 3 mm/s, i.e. at most 0.7 mm more drift in the rest of a load
    load_settle_spin: float = 0.21  # rad/s (12 deg/s): at most 3 deg more turn in the rest of a load
    load_settle_time: float = 0.05  # s: no load ends before this (the object starts at rest: not yet loaded)
    load_calm_time: float = 0.03  # s (2 control periods at 60 Hz) of slow motion in a row: one calm period
    #                              can be a turning point of an oscillation

    # --- protocol "lift" (legacy, NOT default: an open palm carrying the object passes it) ---
    lift_height: float = 0.20  # m
    lift_time: float = 0.35  # s
    hold_time: float = 0.25  # s
    success_min_lift: float = 0.10  # m the object must rise (half the wrist lift)
    success_max_drift: float = 0.04  # m the object may move relative to the hand after closing

    # --- protocol "six_directions" (DexGraspNet: world axes, gravity-sized loads) ---
    direction_time: float = 0.5  # s of gravity along each of +-x, +-y, +-z (world)
    direction_max_drift: float = 0.02  # m the object may move relative to the hand per direction

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ValueError(f"physics.{f.name} must be a finite number, got {v!r}")
            if f.type in (int, "int") and v != int(v):
                raise ValueError(f"physics.{f.name} must be a whole number, got {v!r}")
            object.__setattr__(self, f.name, int(v) if f.type in (int, "int") else float(v))  # numpy scalars too
            lo, lo_ok = _MIN.get(f.name, (0.0, False))
            hi = _MAX.get(f.name, math.inf)
            if v < lo or (v == lo and not lo_ok) or v > hi:
                rel = ">=" if lo_ok else ">"
                raise ValueError(f"physics.{f.name} must be {rel} {lo}" + (f" and <= {hi}" if hi < math.inf else "")
                                 + f", got {v!r}")
        if self.control_hz > self.sim_hz:
            raise ValueError(f"physics.control_hz ({self.control_hz}) must be <= sim_hz ({self.sim_hz})")
        if self.max_pregrasp_distance < self.pregrasp_distance:
            raise ValueError(f"physics.max_pregrasp_distance ({self.max_pregrasp_distance}) must be >= "
                             f"pregrasp_distance ({self.pregrasp_distance})")
        if self.rest_offset >= self.contact_offset:
            raise ValueError(f"physics.rest_offset ({self.rest_offset}) must be < contact_offset ({self.contact_offset})")
        if self.touch_distance > 2 * self.contact_offset:
            raise ValueError(f"physics.touch_distance ({self.touch_distance}) must be <= 2 x contact_offset "
                             f"({2 * self.contact_offset}): PhysX reports no pair farther apart")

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
        if not isinstance(value, dict):
            raise TypeError(f"physics must be a PhysicsConfig or a dict of overrides, got {type(value).__name__}")
        known = {f.name for f in fields(cls)}
        bad = set(value) - known
        if bad:
            raise ValueError(f"physics: unknown parameter(s) {sorted(bad)}; allowed: {sorted(known)}")
        return replace(cls(), **value)


# Lower bounds (value, inclusive?) of the parameters; every other parameter must be > 0.
_MIN = {
    "friction": (0.0, True), "restitution": (0.0, True), "rest_offset": (0.0, True), "touch_distance": (0.0, True),
    "max_initial_penetration": (0.0, True), "object_height": (0.0, False), "pregrasp_distance": (0.0, True),
    "max_pregrasp_distance": (0.0, True), "approach_clearance": (0.0, True),
    "squeeze_amount": (0.0, True), "load_g": (0.0, True), "load_settle_speed": (0.0, True),
    "load_settle_spin": (0.0, True), "solver_position_iterations": (1, True),
    "solver_velocity_iterations": (0, True), "success_min_lift": (0.0, True), "lift_height": (0.0, True),
}

# Upper bounds, where a larger value hangs a trial or no longer means what the parameter says.
_MAX = {
    "sim_hz": 2000.0,  # a trial's cost grows with the rate: 2 kHz is ~8x the default (~1 s a trial); more hangs
    "control_hz": 2000.0,
    "solver_position_iterations": 255, "solver_velocity_iterations": 255,  # PhysX's own limit
    "friction": 10.0, "restitution": 1.0,  # coefficients: > 10 is glue, > 1 creates energy
    "contact_offset": 0.05, "rest_offset": 0.05, "touch_distance": 0.1,  # m; beyond, "touching" is not contact
    "max_initial_penetration": 0.02,  # m: 2 cm inside the object is no grasp to judge
    "load_settle_speed": 0.1, "load_settle_spin": 3.0, "load_settle_time": 5.0, "load_calm_time": 5.0,
    "object_height": 10.0, "pregrasp_distance": 0.5, "max_pregrasp_distance": 0.5, "approach_clearance": 0.02, "squeeze_amount": 1.0, "load_g": 20.0,
    "load_max_drift": 0.5, "load_max_rotation": math.pi, "lift_height": 2.0, "success_min_lift": 2.0,
    "success_max_drift": 0.5, "direction_max_drift": 0.5,
    # phases: a trial of many seconds is a different test (and a slow one)
    "approach_time": 5.0, "close_time": 5.0, "squeeze_time": 5.0, "load_time": 5.0, "lift_time": 5.0,
    "hold_time": 5.0, "direction_time": 5.0,
}


# --- the robust verdict (mg_env.robust): the same trial under K seeded perturbations ---
# What differs between a simulated grasp and the same grasp elsewhere (another machine's float
# rounding, a real hand's calibration, an object's real material): a verdict that flips within these
# is on a knife's edge. 4-19 % of v1's accepted grasps flipped under a 0.5 mm / 0.5 deg nudge.
ROBUST_K = 8  # perturbed trials per grasp: a fraction in steps of 1/8
ROBUST_POSITION = 0.001  # m, wrist offset per axis, uniform in +-1 mm (twice the nudge that flipped verdicts)
ROBUST_ROTATION = math.radians(1.0)  # rad, wrist turn about a random axis, uniform in +-1 deg
ROBUST_FRICTION = 0.10  # friction x U(1 - 0.1, 1 + 0.1): rubber-on-plastic varies this much between samples
ROBUST_MASS = 0.10  # object mass (density) x U(0.9, 1.1): the procedural densities are estimates
