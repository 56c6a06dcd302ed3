"""`MultiGraspEnv`: one hand, one object, one action = one full grasp, judged by physics.

    env = gymnasium.make("MultiGrasp-Allegro-v0")
    obs, info = env.reset(seed=0, options={"object": "cylinder_6x12cm"})
    obs, reward, terminated, truncated, info = env.step(grasp)   # grasp: Grasp or vector
"""
from __future__ import annotations

import string
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..engines import DEFAULT_ENGINE, get_engine
from ..grasp import POSITION_LIMIT, Grasp, as_grasp
from ..hands import HANDS, MAX_HANDS, HandSpec, get_hand
from ..objects import N_POINTS, list_objects, load_asset
from ..physics import PhysicsConfig
from ..protocols import DEFAULT_PROTOCOL, PROTOCOLS, run_trial

_TEXT = string.printable
MAX_INSTRUCTION = 2048  # characters of `reset(options={"instruction": ...})`
# What step() adds to info from mg_env.metrics: nothing, the grasp as placed, or also as closed.
METRICS = (None, "placed", "closed")


MAX_POINTS = 65536  # observed points per cloud: 8x the default; more only costs memory and sampling time


class MultiGraspEnv(gym.Env):
    """One robot hand and one object; the action is ONE grasp, the reward says whether it holds.

    ## Action space
    `Box(6 + n_joints)`: wrist position (m, object frame, each within +-0.5), wrist rotation
    (axis-angle, rad, each component within +-pi), then the hand's joints in `HandSpec.joint_names`
    order within their limits (Allegro 22 numbers, Shadow 28, Panda 7 with the gripper width in m).
    A `mg_env.Grasp` is accepted too. Joints outside their limits are clipped (listed in
    `info["clipped_joints"]`), or raise with `strict=True`; anything else out of range raises
    `ValueError` naming the field, non-numeric input `TypeError`.

    ## Observation space
    `Dict`: `points` and `normals` (n_points x 3, object frame, open3d uniform samples), `scale`
    (max point radius), `hand` (index into `mg_env.HANDS`, fixed at registration), `object` (id),
    `instruction` (text from `reset(options=...)`, at most 2048 printable characters).

    ## Reward
    1.0 when the physical trial succeeds, else 0.0. Default protocol "hold": the hand closes on the
    floating object, then the object's weight pulls it along six hand-frame directions in turn (out
    of the palm first); success needs initial penetration <= `max_initial_penetration`, a hand link
    touching the object, and the object held (moved < 2 cm, turned < 20 deg, still touched) under
    every load. `info["failure"]` names the first check that failed. See `mg_env.protocols`.

    ## Episode end
    Every episode is one step: `terminated=True`. Another `step` without `reset` runs a fresh trial
    on the same object.

    ## Arguments
    `hand`, `objects` (ids) or `split` / `category`, `protocol` ("hold", "six_directions", "lift"),
    `physics` (`PhysicsConfig` or dict of overrides, shared by every engine), `engine` ("physx",
    "mujoco": `mg_env.engines.ENGINES`), `engine_config` (the engine's own parameters, a dict of
    overrides: `MujocoConfig` fields for "mujoco"; "physx" has none, all of its are in `physics`),
    `strict`, `render_mode` ("rgb_array"), `n_points`, `metrics` (None, "placed", "closed"), `record`
    (keep the trial's poses in `env.unwrapped.last_trajectory`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        hand: str | HandSpec = "allegro",
        objects: list[str] | None = None,
        split: str | None = "train",
        category: str | None = None,
        protocol: str = DEFAULT_PROTOCOL,
        physics: PhysicsConfig | dict | None = None,
        strict: bool = False,
        render_mode: str | None = None,
        n_points: int = N_POINTS,
        metrics: str | None = "placed",
        engine: str = DEFAULT_ENGINE,
        record: bool = False,
        engine_config: dict | None = None,
    ):
        self.spec_hand = get_hand(hand)
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']} or None")
        if metrics not in METRICS:
            raise ValueError(f"metrics {metrics!r} is not one of {METRICS}")
        if not isinstance(strict, (bool, np.bool_)):
            raise TypeError(f"strict must be True or False, got {strict!r}")
        if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or not 1 <= n_points <= MAX_POINTS:
            raise ValueError(f"n_points must be an integer in [1, {MAX_POINTS}], got {n_points!r}")
        if isinstance(objects, str):  # one id, not a sequence of one-letter ids
            objects = [objects]
        scene_class = get_engine(engine)
        self.protocol, self.strict, self.render_mode, self.n_points = protocol, bool(strict), render_mode, int(n_points)
        self.metrics, self.engine, self.record = metrics, engine, bool(record)
        self.physics = PhysicsConfig.make(physics)
        self.objects = list(objects) if objects is not None else list_objects(split=split, category=category)
        if not self.objects:
            raise ValueError(f"no objects for split={split!r}, category={category!r}")
        known = set(list_objects(source="all"))  # the real set too, when named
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
            "hand": spaces.Discrete(MAX_HANDS),
            "object": spaces.Text(max_length=128, charset=_TEXT),
            "instruction": spaces.Text(min_length=0, max_length=MAX_INSTRUCTION, charset=_TEXT),
        })
        self.sim = scene_class(spec, self.physics, engine_config)
        self.asset = None
        self.instruction = ""
        self._obs = None
        self._last = None  # last grasp, for render
        self._closed = False
        self.last_wall_time = 0.0  # seconds the last step took
        self.last_trajectory: list | None = None  # poses of the last trial, with record=True

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open()
        super().reset(seed=seed)
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"reset options must be a dict, got {type(options).__name__}")
        options = dict(options or {})
        bad = set(options) - {"object", "instruction"}
        if bad:
            raise ValueError(f"reset options: unknown key(s) {sorted(bad)}; allowed: 'object', 'instruction'")
        object_id = options.get("object")
        if object_id is None:
            object_id = self.objects[int(self.np_random.integers(len(self.objects)))]
        elif object_id not in self.objects:
            shown = ", ".join(self.objects[:10]) + (f", ... ({len(self.objects)} in all)" if len(self.objects) > 10 else "")
            raise ValueError(f"reset option 'object'={object_id!r} is not an object of this env; allowed: {shown}")
        instruction = options.get("instruction", "")
        if not isinstance(instruction, str) or any(c not in _TEXT for c in instruction):
            raise ValueError("reset option 'instruction' must be a printable ASCII string")
        if len(instruction) > MAX_INSTRUCTION:
            raise ValueError(f"reset option 'instruction' has {len(instruction)} characters; at most {MAX_INSTRUCTION}")
        self.instruction = instruction
        if self.asset is None or self.asset.object_id != object_id:
            self.asset = load_asset(object_id)
            self.sim.set_object(self.asset)
            if self.metrics is not None:  # build the metrics' open3d scene now, not in the first step
                from ..metrics import object_query

                object_query(self.asset)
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
        return self._observation(), {"object": object_id, "category": self.asset.category, "hand": self.spec_hand.name,
                                     "object_mass": float(self.asset.mass), "geometry": self.asset.geometry}

    def step(self, action):
        self._check_open()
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

    def __reduce__(self):
        raise TypeError("a MultiGraspEnv holds a live physics scene and cannot be pickled: pickle its id and "
                        "arguments (env.spec) and make it again, or use mg_env.make_vec for envs in other processes")

    def close(self):
        """Release the physics scene; `reset` and `step` raise afterwards."""
        if not self._closed:
            self.sim.close()
            self._closed = True
        super().close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this env is closed; make a new one")

    def _observation(self) -> dict:
        """A fresh copy each call: callers may keep or modify what they get."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self._obs.items()}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from ..vis.plots import render_grasp_rgb

        grasp = self._last
        return render_grasp_rgb(self.spec_hand, grasp, self._obs["points"] if self._obs else None, asset=self.asset)

    # --- the trial -------------------------------------------------------------------------
    def run_trial(self, grasp: Grasp) -> dict:
        """One physical grasp trial of `grasp` (already validated) on the current object, in a freshly
        reset scene: equal grasps give equal infos, whatever ran before."""
        self._last = grasp
        self.sim.reset()
        frames = [] if self.record else None
        info = run_trial(self.sim, grasp, self.protocol, frames)
        self.last_trajectory = frames
        info.update(object=self.asset.object_id, hand=self.spec_hand.name, geometry=self.asset.geometry)
        if self.metrics == "closed":
            info["metrics_closed"] = self._metrics(Grasp.from_vector(self.spec_hand, info["closed_grasp"]))
        if self.metrics is not None:
            info["metrics"] = self._metrics(grasp)
        return info

    def _metrics(self, grasp: Grasp) -> dict:
        from ..metrics import grasp_metrics

        return grasp_metrics(self.spec_hand, grasp, self.asset)
