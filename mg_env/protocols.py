"""The grasp trial: one function per protocol, written against a small engine interface.

Every protocol starts the same way (`place_and_close`): the initial penetration of the hand placed
at the grasp is measured geometrically (`mg_env.metrics.penetration.initial_penetration`: the hand's
collision shapes against the object's collision model, the same in every engine), then the hand is
teleported to a pre-grasp backed off along its approach axis with the fingers open, as far back as
it takes to start clear of the object (`clear_start`; none within reach: "approach blocked"); the wrist moves to the grasp, the fingers close on ramped targets and squeeze a
little further, with the object floating. A grasp that has failed by then (initial penetration, no
hand link touching after closing) is judged without loads; the others are loaded by a protocol:

- "hold" (default): the object's weight pulls it along the six axes of the HAND (wrist) frame in
  turn, out of the palm first, each from the same closed state. Success: in every direction the
  object moves less than `load_max_drift` and turns less than `load_max_rotation` relative to the
  hand, and is still touched. A palm that merely carries the object fails, whichever way it faces.
- "six_directions" (DexGraspNet): the same loads along the six WORLD axes, drift only.
- "lift" (legacy, credits carries): gravity down, the wrist lifts `lift_height` and holds.

The engine interface is `mg_env.engines.Scene`, implemented by `mg_env.engines.physx.GraspScene`
(PhysX) and `mg_env.engines.mujoco.MujocoScene`. The engine has no gravity: every load, gravity
included, is a force on the object's centre of mass.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .engines import Scene
from .grasp import Grasp
from .hands import HandSpec
from .metrics.penetration import initial_penetration
from .physics import GRAVITY, PhysicsConfig

PROTOCOLS = ("hold", "six_directions", "lift")
DEFAULT_PROTOCOL = "hold"
_AXES = np.eye(3)
_AXIS_NAMES = ("x", "y", "z")
WORLD_DIRECTIONS = [(s * _AXES[i], f"world {'+' if s > 0 else '-'}{_AXIS_NAMES[i]}") for i in range(3) for s in (1, -1)]


@dataclass
class Trial:
    """What one trial needs, and what it has measured so far."""

    scene: Scene
    spec: HandSpec
    physics: PhysicsConfig
    grasp: Grasp
    frames: list | None = None  # recorded poses, when asked for
    periods: int = 0  # control periods simulated
    T_grasp: np.ndarray = field(init=False)
    q_squeeze: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        T_obj = np.eye(4)
        T_obj[:3, 3] = self.scene.object_origin
        self.T_grasp = T_obj @ self.grasp.to_matrix()
        self.q_squeeze = self.spec.closed_pose(self.grasp.joints, self.physics.squeeze_amount)

    @property
    def hand_link(self) -> str:
        return self.spec.tree.root

    def drive(self, T_wrist: np.ndarray, q: np.ndarray, phase: str, force: np.ndarray | None = None) -> None:
        """Targets for one control period, then the period itself (and a recorded frame)."""
        self.scene.set_targets(T_wrist, self.spec.tree_qpos(q))
        self.hold_still(phase, force)

    def hold_still(self, phase: str, force: np.ndarray | None = None) -> None:
        self.scene.control_step(force)
        self.periods += 1
        if self.frames is not None:
            self.record(phase)

    def record(self, phase: str) -> None:
        s = self.scene
        self.frames.append({"t": len(self.frames) / self.physics.control_hz, "phase": phase,
                            "object": s.object_pose(), "links": {n: s.link_pose(n) for n in self.spec.tree.links}})

    def relative_pose(self) -> np.ndarray:
        """Object pose in the hand (wrist link) frame."""
        return np.linalg.inv(self.scene.link_pose(self.hand_link)) @ self.scene.object_pose()

    def touching(self) -> list[str]:
        """Hand links within `touch_distance` of the object, sorted."""
        d = self.physics.touch_distance
        return sorted(l for l, sep, _ in self.scene.hand_object_contacts() if sep <= d)


def failure_kind(failure: str) -> str:
    """`info["failure"]` without its numbers, for counting: "object slipped under the load out of the palm (wrist +x)"."""
    return re.sub(r"\s*[<>]?\s*-?\d+(\.\d+)?\s*(mm|cm|deg)\b", "", failure).strip()


def _lerp(a: np.ndarray, b: np.ndarray, n: int):
    for k in range(1, n + 1):
        yield a + (b - a) * (k / n)


def motion(start: np.ndarray, end: np.ndarray) -> tuple[float, float]:
    """(distance m, angle rad) between two object-in-hand poses."""
    drift = float(np.linalg.norm(end[:3, 3] - start[:3, 3]))
    c = (np.trace(start[:3, :3].T @ end[:3, :3]) - 1.0) / 2.0
    return drift, float(np.arccos(np.clip(c, -1.0, 1.0)))


def probe_placed(t: Trial) -> tuple[list, float]:
    """Contacts of the hand placed exactly at the grasp, the object held still (which links touch),
    and the engine's own deepest penetration (m: its contacts' separation, kept for comparison)."""
    t.scene.place_object()
    t.scene.set_hand(t.T_grasp, t.spec.tree_qpos(t.grasp.joints))
    contacts = t.scene.probe_contacts()
    return contacts, max([0.0] + [-sep for _, sep, _ in contacts])


def start_distances(ph: PhysicsConfig) -> list[float]:
    """Where the open hand may start, back along the approach axis: pregrasp_distance, then steps of
    it up to max_pregrasp_distance."""
    step = ph.pregrasp_distance
    if step <= 0:
        return [0.0]
    n = max(1, int(np.floor(ph.max_pregrasp_distance / step + 1e-9)))
    return [step * k for k in range(1, n + 1)]


def clear_start(t: Trial, q_open: np.ndarray, approach: np.ndarray) -> float | None:
    """How far back along the `approach` axis (object frame = world rotation) the open hand starts: the
    nearest of `start_distances` at which it is clear of the object's collision model (no trial starts
    in collision: one that did shoved the object before the grasp began), or None when none is."""
    for d in start_distances(t.physics):
        start = Grasp(t.spec.name, t.grasp.position - approach * d, t.grasp.rotation, q_open)
        if initial_penetration(t.spec, start, t.scene.asset) <= t.physics.approach_clearance:
            return d
    return None


def place_and_close(t: Trial) -> dict:
    """Initial penetration at the grasp pose, then a clear start, approach, ramped close and squeeze.
    Returns early (no motion simulated) when no clear start exists."""
    s, spec, ph = t.scene, t.spec, t.physics
    initial, engine_pen = probe_placed(t)
    initial_links = sorted(l for l, sep, _ in initial if sep <= ph.touch_distance)
    placed = {"max_penetration": initial_penetration(spec, t.grasp, s.asset), "engine_penetration": float(engine_pen),
              "initial_contact_links": initial_links}
    q_open = spec.opened_pose(t.grasp.joints)
    approach_world = t.T_grasp[:3, :3] @ np.asarray(spec.approach)
    start = clear_start(t, q_open, approach_world)
    placed["pregrasp_distance"] = start
    if start is None:
        return {**placed, "closed_contact_links": []}
    T_pre = t.T_grasp.copy()
    T_pre[:3, 3] -= approach_world * start
    s.place_object()
    s.set_hand(T_pre, spec.tree_qpos(q_open))
    if t.frames is not None:
        t.record("pre-grasp")
    approach_steps = ph.steps(ph.approach_time * start / ph.pregrasp_distance) if ph.pregrasp_distance else 1
    for p in _lerp(T_pre[:3, 3], t.T_grasp[:3, 3], approach_steps):
        T = t.T_grasp.copy()
        T[:3, 3] = p
        t.drive(T, q_open, "approach")
    for q in _lerp(q_open, t.grasp.joints, ph.steps(ph.close_time)):
        t.drive(t.T_grasp, q, "close")
    for q in _lerp(t.grasp.joints, t.q_squeeze, ph.steps(ph.squeeze_time)):
        t.drive(t.T_grasp, q, "squeeze")
    return {**placed, "closed_contact_links": t.touching()}


def hand_directions(t: Trial) -> list[tuple[np.ndarray, str]]:
    """The six wrist-frame axes in world coordinates, out of the palm first, into the palm last."""
    R = t.T_grasp[:3, :3]
    a = np.asarray(t.spec.approach, dtype=np.float64)
    k = int(np.argmax(np.abs(a)))
    out = [(R @ a, f"out of the palm (wrist {'+' if a[k] > 0 else '-'}{_AXIS_NAMES[k]})")]
    for i in range(3):
        if i != k:
            out += [(s * R[:, i], f"wrist {'+' if s > 0 else '-'}{_AXIS_NAMES[i]}") for s in (1, -1)]
    out.append((-R @ a, f"into the palm (wrist {'-' if a[k] > 0 else '+'}{_AXIS_NAMES[k]})"))
    return out


def apply_load(t: Trial, force: np.ndarray, label: str, start: np.ndarray, seconds: float, max_drift: float,
               max_turn: float) -> tuple[float, float]:
    """`force` on the object for `seconds`, or until it has settled in the hand (PhysicsConfig's
    load_settle_*: slow for load_calm_time, and unable at that pace to reach `max_drift` / `max_turn` in
    the time left); returns the object's (drift m, turn rad) relative to the hand since `start`."""
    ph = t.physics
    n, dt = ph.steps(seconds), 1.0 / ph.control_hz
    earliest, calm_needed = ph.steps(ph.load_settle_time), ph.steps(ph.load_calm_time)
    v_max, w_max = ph.load_settle_speed * dt, ph.load_settle_spin * dt  # per control period
    rel, calm = start, 0
    for k in range(1, n + 1):
        t.hold_still(f"load {label}", force)
        prev, rel = rel, t.relative_pose()
        if v_max <= 0 or k == n:
            continue
        step, spin = motion(prev, rel)
        calm = calm + 1 if step <= v_max and spin <= w_max else 0
        if k >= earliest and calm >= calm_needed:
            drift, turn = motion(start, rel)
            if drift + v_max * (n - k) <= max_drift and turn + w_max * (n - k) <= max_turn:
                return drift, turn
    return motion(start, rel)


def load_test(t: Trial, directions, check_rotation: bool, stop_at_failure: bool) -> tuple[list, dict]:
    """Each load from the same closed state; returns (checks, info)."""
    s, ph = t.scene, t.physics
    closed = s.get_state()
    start = t.relative_pose()
    weight = ph.load_g * s.object_mass() * GRAVITY
    seconds = ph.load_time if check_rotation else ph.direction_time
    max_drift = ph.load_max_drift if check_rotation else ph.direction_max_drift
    checks, drifts, turns = [], [], []
    for d, label in directions:
        s.set_state(closed)
        drift, turn = apply_load(t, weight * d, label, start, seconds, max_drift,
                                 ph.load_max_rotation if check_rotation else np.inf)
        drifts.append(drift)
        turns.append(turn)
        ok = [(drift <= max_drift, f"object slipped {drift * 100:.1f} cm under the load {label}")]
        if check_rotation:
            ok.append((turn <= ph.load_max_rotation, f"object turned {np.degrees(turn):.0f} deg under the load {label}"))
        ok.append((bool(t.touching()), f"hand lost the object under the load {label}"))
        checks += ok
        if stop_at_failure and not all(c for c, _ in ok):
            break
    info = {"direction_drifts": drifts, "direction_rotations": turns, "drift": max(drifts),
            "rotation": max(turns), "lift_height": 0.0, "directions_tested": len(drifts)}
    return checks, info


def hold(t: Trial) -> tuple[list, dict]:
    return load_test(t, hand_directions(t), check_rotation=True, stop_at_failure=True)


def six_directions(t: Trial) -> tuple[list, dict]:
    return load_test(t, WORLD_DIRECTIONS, check_rotation=False, stop_at_failure=False)


def lift(t: Trial) -> tuple[list, dict]:
    """Legacy: world gravity on, the wrist rises. An open palm under the object passes it."""
    s, ph = t.scene, t.physics
    start, z0 = t.relative_pose(), s.object_pose()[2, 3]
    gravity = np.array([0.0, 0.0, -s.object_mass() * GRAVITY])
    n = ph.steps(ph.lift_time)
    T = t.T_grasp.copy()
    for k in range(1, n + 1):
        T[2, 3] = t.T_grasp[2, 3] + ph.lift_height * k / n
        t.drive(T, t.q_squeeze, "lift", gravity)
    for _ in range(ph.steps(ph.hold_time)):
        t.hold_still("hold", gravity)
    rise = float(s.object_pose()[2, 3] - z0)
    drift, turn = motion(start, t.relative_pose())
    checks = [(bool(t.touching()), "no hand contact at the end"),
              (rise >= ph.success_min_lift, f"object rose {rise * 100:.1f} cm < {ph.success_min_lift * 100:.0f} cm"),
              (drift <= ph.success_max_drift, f"object slipped {drift * 100:.1f} cm in the hand")]
    return checks, {"lift_height": rise, "drift": drift, "rotation": turn}


RUNNERS = {"hold": hold, "six_directions": six_directions, "lift": lift}


def untested(protocol: str) -> dict:
    """A protocol's load fields when no load was simulated (the grasp failed before the loads): no
    motion measured, no direction tested."""
    if protocol == "lift":
        return {"lift_height": 0.0, "drift": 0.0, "rotation": 0.0}
    return {"direction_drifts": [], "direction_rotations": [], "drift": 0.0, "rotation": 0.0,
            "lift_height": 0.0, "directions_tested": 0}


def run_trial(scene: Scene, grasp: Grasp, protocol: str = DEFAULT_PROTOCOL, frames: list | None = None) -> dict:
    """One physical trial of a validated `grasp` on the scene's object; returns the env's `info`."""
    if protocol not in RUNNERS:
        raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")
    spec, ph = scene.spec, scene.physics
    t = Trial(scene, spec, ph, grasp, frames)
    n0 = scene.n_steps
    placed = place_and_close(t)
    closed = Grasp.from_matrix(spec, np.linalg.inv(scene.object_pose()) @ scene.link_pose(t.hand_link),
                               spec.grasp_joints(scene.tree_q()))
    pen = placed["max_penetration"]
    first = [(pen <= ph.max_initial_penetration,
              f"initial penetration {pen * 1000:.1f} mm > {ph.max_initial_penetration * 1000:.1f} mm"),
             (placed["pregrasp_distance"] is not None,
              f"approach blocked: the open hand collides with the object at every start up to "
              f"{max(start_distances(ph)) * 100:.0f} cm back along the approach axis")]
    if protocol != "lift":  # the legacy lift, as it always was, asks for contact at the end only
        first.append((bool(placed["closed_contact_links"]), "no hand link touches the object after closing"))
    # The verdict is the first failed check, and these come first: once one fails, the loads cannot
    # change it, so they are not simulated (a penetrating grasp that held ran all six loads, the larger
    # part of a trial; most of retrieval's failed proposals penetrate or touch nothing: docs/physics.md)
    loads_tested = all(ok for ok, _ in first)
    checks, info = RUNNERS[protocol](t) if loads_tested else ([], untested(protocol))
    checks = first + checks
    failure = next((why for ok, why in checks if not ok), "")
    end = t.touching()
    steps = scene.n_steps - n0
    info.update(placed)
    info.update(
        protocol=protocol,
        loads_tested=loads_tested,  # False: the grasp failed at placement or closing; no load was simulated
        success=not failure,
        failure=failure,  # "" on success, else the first failed check, in words
        n_contacts=len(end),
        contact_links=end,
        fingers_in_contact=sorted({spec.finger_of_link(l) for l in end}),
        closed_fingers=sorted({spec.finger_of_link(l) for l in placed["closed_contact_links"]}),
        closed_grasp=[float(x) for x in closed.to_vector()],  # the hand as closed, in the object frame
        object_mass=float(scene.object_mass()),
        sim_steps=int(steps),  # engine steps
        sim_time=t.periods / ph.control_hz,  # simulated seconds
    )
    return info
