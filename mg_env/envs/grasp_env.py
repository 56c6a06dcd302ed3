"""`MultiGraspEnv`: one hand, one object, one action = one full grasp, judged by physics.

    env = gymnasium.make("MultiGrasp-Allegro-v0")
    obs, info = env.reset(seed=0, options={"object": "cylinder_6x12cm"})
    obs, reward, terminated, truncated, info = env.step(grasp)   # grasp: Grasp or vector

`step` runs one physical trial in SAPIEN (protocol "lift" by default, or "six_directions") and
returns reward 1.0 when the object was lifted with the hand and is still held, else 0.0. Every
episode is one step long (`terminated=True`). Physical parameters: `mg_env.physics.PhysicsConfig`.
"""
from __future__ import annotations

import string
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..grasp import POSITION_LIMIT, Grasp, as_grasp
from ..hands import HANDS, HandSpec, get_hand
from ..objects import N_POINTS, list_objects, load_asset
from ..physics import PhysicsConfig
from ..sim import GraspScene

from . import PROTOCOLS
_TEXT = string.printable
# What step() adds to info from mg_env.metrics: nothing, the grasp as placed, or also as closed.
METRICS = (None, "placed", "closed")
SIX_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


def _lerp(a: np.ndarray, b: np.ndarray, n: int):
    for k in range(1, n + 1):
        yield a + (b - a) * (k / n)


class MultiGraspEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        hand: str | HandSpec = "allegro",
        objects: list[str] | None = None,
        split: str | None = "train",
        category: str | None = None,
        protocol: str = "lift",
        physics: PhysicsConfig | dict | None = None,
        strict: bool = False,
        render_mode: str | None = None,
        n_points: int = N_POINTS,
        metrics: str | None = "placed",
    ):
        self.spec_hand = get_hand(hand)
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']} or None")
        if metrics not in METRICS:
            raise ValueError(f"metrics {metrics!r} is not one of {METRICS}")
        self.protocol, self.strict, self.render_mode, self.n_points = protocol, strict, render_mode, n_points
        self.metrics = metrics
        self.physics = PhysicsConfig.make(physics)
        self.objects = list(objects) if objects is not None else list_objects(split=split, category=category)
        if not self.objects:
            raise ValueError(f"no objects for split={split!r}, category={category!r}")
        known = set(list_objects())
        unknown = [o for o in self.objects if o not in known]
        if unknown:
            raise ValueError(f"unknown object(s) {unknown}; see mg_env.objects.list_objects()")

        spec = self.spec_hand
        lim = spec.joint_limits
        self.action_space = spaces.Box(
            low=np.concatenate([[-POSITION_LIMIT] * 3, [-np.pi] * 3, lim[:, 0]]).astype(np.float32),
            high=np.concatenate([[POSITION_LIMIT] * 3, [np.pi] * 3, lim[:, 1]]).astype(np.float32),
            dtype=np.float32,
        )
        self.observation_space = spaces.Dict({
            "points": spaces.Box(-1.0, 1.0, (n_points, 3), np.float32),
            "normals": spaces.Box(-1.0, 1.0, (n_points, 3), np.float32),
            "scale": spaces.Box(0.0, 1.0, (1,), np.float32),
            "hand": spaces.Discrete(len(HANDS)),
            "object": spaces.Text(max_length=128, charset=_TEXT),
            "instruction": spaces.Text(min_length=0, max_length=2048, charset=_TEXT),
        })
        self.sim = GraspScene(spec, self.physics)
        self.asset = None
        self.instruction = ""
        self._obs = None
        self._last = None  # last grasp, for render
        self.last_wall_time = 0.0  # seconds the last step took

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        bad = set(options) - {"object", "instruction"}
        if bad:
            raise ValueError(f"reset options: unknown key(s) {sorted(bad)}; allowed: 'object', 'instruction'")
        object_id = options.get("object")
        if object_id is None:
            object_id = self.objects[int(self.np_random.integers(len(self.objects)))]
        elif object_id not in self.objects and object_id not in set(list_objects()):
            raise ValueError(f"reset option 'object'={object_id!r} is unknown; allowed: {self.objects[:10]}...")
        instruction = options.get("instruction", "")
        if not isinstance(instruction, str) or any(c not in _TEXT for c in instruction):
            raise ValueError("reset option 'instruction' must be a printable ASCII string")
        self.instruction = instruction
        if self.asset is None or self.asset.object_id != object_id:
            self.asset = load_asset(object_id)
            self.sim.set_object(self.asset)
            if self.metrics is not None:  # build the metrics' open3d scene now, not in the first step
                from ..metrics import object_query

                object_query(self.asset)
        self.sim.place_object()
        self.sim.park_hand()
        self._last = None
        pc = self.asset.point_cloud(self.n_points)
        self._obs = {
            "points": pc.points,
            "normals": pc.normals,
            "scale": np.array([pc.scale], dtype=np.float32),
            "hand": list(HANDS).index(self.spec_hand.name),
            "object": object_id,
            "instruction": instruction,
        }
        return self._observation(), {"object": object_id, "category": self.asset.category, "hand": self.spec_hand.name}

    def step(self, action):
        if self.asset is None:
            raise RuntimeError("call reset() before step()")
        grasp, clipped = as_grasp(action, self.spec_hand).validated(strict=self.strict)
        t0 = time.perf_counter()
        info = self.run_trial(grasp)
        info["clipped_joints"] = clipped
        # Wall time is kept out of `info` so that equal seeds and grasps give equal infos.
        self.last_wall_time = time.perf_counter() - t0
        reward = 1.0 if info["success"] else 0.0
        return self._observation(), reward, True, False, info

    def _observation(self) -> dict:
        """A fresh copy each call: callers may keep or modify what they get."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self._obs.items()}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from ..viz import render_grasp_rgb

        grasp = self._last
        return render_grasp_rgb(self.spec_hand, grasp, self._obs["points"] if self._obs else None)

    # --- the trial -------------------------------------------------------------------------
    def run_trial(self, grasp: Grasp) -> dict:
        """One physical grasp trial of `grasp` (already validated) on the current object."""
        spec, ph, sim = self.spec_hand, self.physics, self.sim
        self._last = grasp
        T_obj = np.eye(4)
        T_obj[:3, 3] = sim.object_origin
        T_grasp = T_obj @ grasp.to_matrix()
        q_grasp = grasp.joints
        steps = 0

        # 1. Initial penetration: hand placed exactly at the grasp, one step to collect contacts.
        sim.place_object()
        sim.set_hand(T_grasp, spec.tree_qpos(q_grasp))
        sim.step(1)
        steps += 1
        initial = sim.hand_object_contacts()
        max_pen = max([0.0] + [-sep for _, sep, _ in initial])

        # 2. Pre-grasp: backed off along the approach axis, fingers open.
        approach_world = T_grasp[:3, :3] @ np.asarray(spec.approach)
        T_pre = T_grasp.copy()
        T_pre[:3, 3] -= approach_world * ph.pregrasp_distance
        q_open = spec.opened_pose(q_grasp)
        sim.place_object()
        sim.set_hand(T_pre, spec.tree_qpos(q_open))

        def drive(T_wrist: np.ndarray, q: np.ndarray) -> None:
            nonlocal steps
            sim.set_targets(sim.hand_targets(T_wrist, spec.tree_qpos(q)))
            sim.step(ph.substeps)
            steps += ph.substeps

        # 3. Approach, 4. close (ramped), 5. squeeze past the grasp.
        w_pre, w_grasp = sim.hand_targets(T_pre, np.zeros(0)), sim.hand_targets(T_grasp, np.zeros(0))
        for w in _lerp(w_pre, w_grasp, ph.steps(ph.approach_time)):
            T = T_grasp.copy()
            T[:3, 3] = w[:3]
            drive(T, q_open)
        for q in _lerp(q_open, q_grasp, ph.steps(ph.close_time)):
            drive(T_grasp, q)
        q_squeeze = spec.closed_pose(q_grasp, ph.squeeze_amount)
        for q in _lerp(q_grasp, q_squeeze, ph.steps(ph.squeeze_time)):
            drive(T_grasp, q)

        hand_link = spec.tree.root
        rel_start = np.linalg.inv(sim.link_pose(hand_link)) @ sim.object_pose()
        obj_z0 = sim.object_pose()[2, 3]
        info = {"protocol": self.protocol}
        closed_contacts = sim.hand_object_contacts()
        if self.metrics == "closed":
            info["metrics_closed"] = self._metrics(self._closed_grasp())

        if self.protocol == "lift":
            sim.object.disable_gravity = False
            T_lift = T_grasp.copy()
            T_lift[2, 3] += ph.lift_height
            n_lift = ph.steps(ph.lift_time)
            for k in range(1, n_lift + 1):
                T = T_grasp.copy()
                T[2, 3] += ph.lift_height * k / n_lift
                drive(T, q_squeeze)
            for _ in range(ph.steps(ph.hold_time)):
                drive(T_lift, q_squeeze)
            rel_end = np.linalg.inv(sim.link_pose(hand_link)) @ sim.object_pose()
            lift = float(sim.object_pose()[2, 3] - obj_z0)
            drift = float(np.linalg.norm(rel_end[:3, 3] - rel_start[:3, 3]))
            end_contacts = sim.hand_object_contacts()
            checks = [(len(end_contacts) > 0, "no hand contact at the end"),
                      (lift >= ph.success_min_lift, f"object rose {lift * 100:.1f} cm < {ph.success_min_lift * 100:.0f} cm"),
                      (drift <= ph.success_max_drift, f"object slipped {drift * 100:.1f} cm in the hand")]
            info.update(lift_height=lift, drift=drift)
        else:
            state = (sim.hand.get_qpos(), sim.hand.get_qvel(), sim.object.entity_pose,
                     sim.object.linear_velocity, sim.object.angular_velocity)
            drifts = []
            mass = sim.object.mass
            targets = sim.hand_targets(T_grasp, spec.tree_qpos(q_squeeze))
            for d in SIX_DIRECTIONS:
                sim.hand.set_qpos(state[0])
                sim.hand.set_qvel(state[1])
                sim.object.entity_pose = state[2]
                sim.object.linear_velocity, sim.object.angular_velocity = state[3], state[4]
                sim.set_targets(targets)
                force = (d * 9.81 * mass).astype(np.float32)
                for _ in range(ph.steps(ph.direction_time) * ph.substeps):
                    sim.object.add_force_torque(force, np.zeros(3, dtype=np.float32))
                    sim.step(1)
                    steps += 1
                rel = np.linalg.inv(sim.link_pose(hand_link)) @ sim.object_pose()
                drifts.append(float(np.linalg.norm(rel[:3, 3] - rel_start[:3, 3])))
            end_contacts = sim.hand_object_contacts()
            checks = [(len(closed_contacts) > 0, "no hand contact after closing"),
                      (max(drifts) <= ph.direction_max_drift,
                       f"object slipped {max(drifts) * 100:.1f} cm under one of the six directions")]
            info.update(direction_drifts=drifts, drift=max(drifts), lift_height=0.0)

        checks.insert(0, (max_pen <= ph.success_max_penetration,
                          f"initial penetration {max_pen * 100:.1f} cm > {ph.success_max_penetration * 100:.0f} cm"))
        failure = next((why for ok, why in checks if not ok), "")
        success = not failure
        info.update(
            success=bool(success),
            failure=failure,  # "" on success, else the first failed check, in words
            max_penetration=float(max_pen),
            initial_contact_links=sorted(l for l, _, _ in initial),
            n_contacts=len(end_contacts),
            contact_links=sorted(l for l, _, _ in end_contacts),
            fingers_in_contact=sorted({spec.finger_of_link(l) for l, _, _ in end_contacts}),
            sim_steps=steps,
            sim_time=steps / ph.sim_hz,
            object=self.asset.object_id,
            hand=spec.name,
        )
        if self.metrics is not None:
            info["metrics"] = self._metrics(grasp)
        return info

    def _metrics(self, grasp: Grasp) -> dict:
        from ..metrics import grasp_metrics

        return grasp_metrics(self.spec_hand, grasp, self.asset)

    def _closed_grasp(self) -> Grasp:
        """The hand as the simulation closed it, as a grasp in the object frame."""
        sim, spec = self.sim, self.spec_hand
        T = np.linalg.inv(sim.object_pose()) @ sim.link_pose(spec.tree.root)
        tree_q = sim.hand.get_qpos()[6:]
        return Grasp.from_matrix(spec, T, spec.grasp_joints(tree_q))
