"""`RefineEnv`: a MultiGrasp env whose action corrects a base agent's proposal (the RL view).

    env = RefineEnv(gym.make("MultiGrasp-Panda-v0", metrics=None), make_agent("retrieval", dataset=D))
    feats, info = env.reset(seed=0)           # features of the base agent's proposal (features.py)
    feats, reward, terminated, truncated, info = env.step(residual)   # residual in [-1, 1]^7

On reset the wrapped env picks an object (its own seeded choice among its objects), the base
agent proposes a grasp from the observation, and the observation becomes the proposal's features.
With `instructions` (object -> instructions, e.g. the train split's requests for that object) each
episode asks for one of them, as the evaluation does, so the proposals are the instruction-
conditioned ones an agent makes at test time.
`step(residual)` applies the bounded residual (features.apply_residual) and runs the same
`env.step(grasp)` as everything else: physics judges the refined grasp. The reward is the env's
success, optionally shaped (`RewardWeights`). Spaces are the same for every hand (padded), so
envs of different hands share one vector env.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial import cKDTree

from mg_env.grasp import Grasp

from ..base import Agent
from ..fitting import fit_cost
from .features import ACTION_DIM, N_LOCAL_POINTS, RESIDUAL, STATE_DIM, ResidualBounds, apply_residual, refiner_features


@dataclass(frozen=True)
class RewardWeights:
    """reward = success + contact * (fingers touching / fingers) - fit * fit_cost (agents.fitting: mean
    finger gap to the observed cloud in cm + 10 x cloud penetration beyond 2 mm) - penetration *
    initial depth in physics (cm) - proposal * mean(residual^2). Only `success` is the env's verdict;
    the rest are hints."""

    success: float = 1.0  # the env's reward: the grasp holds against the loads
    contact: float = 0.1  # dense hint while holds are rare (~10 % of retrieval's proposals): fingers that
    # touch after closing are a step towards a hold; 0.1 keeps a full-contact failure well below a success.
    # (info["fingers_in_contact"]: at the trial's end, after the loads; for a grasp failed before them,
    # after closing: since 55e3279 such grasps are not loaded, refiner_v0h-v3 were trained before it)
    # Dense geometric hint: retrieval's proposals mostly fail with fingers short of the surface ("no hand
    # link touches": 10 of 30 Allegro, 18 of 30 Panda proposals on train objects) or too deep; the
    # fit cost says by how much. 0.05: a 2 cm mean gap costs 0.1, like a full-contact bonus. Without it
    # (success + contact only) 12 K grasps of PPO left train success flat at ~2.5 %.
    fit: float = 0.05
    penetration: float = 0.0  # per cm of initial penetration; off by default: the env already fails > 3 mm
    proposal: float = 0.05  # stay near the proposal (its part, its CD); a full-bound residual costs 0.05

    def reward(self, info: dict, residual: np.ndarray, n_fingers: int, fit_cost: float = 0.0) -> float:
        touching = len(info.get("fingers_in_contact", ())) / max(n_fingers, 1)
        return float(self.success * float(info["success"]) + self.contact * touching - self.fit * fit_cost
                     - self.penetration * 100.0 * float(info.get("max_penetration", 0.0))
                     - self.proposal * float(np.mean(np.square(residual))))


REWARD = RewardWeights()
FIT_POINTS = 2048


Proposer = Agent | Callable[[dict], Grasp]


class RefineEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """See the module docstring. `proposer`: an `Agent` (re-seeded every episode from the env's
    random stream), any callable obs -> Grasp, or a list of them (one picked per episode).
    `deterministic=True` says the proposers' grasp depends only on (object, instruction), as
    retrieval's and a cvae's at z_scale 0 do: proposals and their features are then computed once
    per (object, instruction) and reused, so training pays for physics, not for proposing the same
    grasp again. `instructions`: object -> the instructions an episode on it may ask (one drawn per
    reset; an object without any gets the empty one); reset options still override."""

    def __init__(self, env: gym.Env, proposer: Proposer | list[Proposer], reward: RewardWeights = REWARD,
                 bounds: ResidualBounds = RESIDUAL, deterministic: bool = False,
                 instructions: dict[str, list[str]] | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, proposer=proposer, reward=reward, bounds=bounds,
                                                 deterministic=deterministic, instructions=instructions)
        gym.Wrapper.__init__(self, env)  # (RecordConstructorArgs: env checkers re-create it)
        self.instructions = instructions
        self._rng = np.random.default_rng()
        self.proposers = list(proposer) if isinstance(proposer, (list, tuple)) else [proposer]
        self.weights, self.bounds, self.deterministic = reward, bounds, deterministic
        self._cache: dict = {}
        self._k = 0  # which proposer made the current proposal
        self._clouds: dict = {}  # object -> (FIT_POINTS of its cloud, their kd-tree), for the fit-cost hint
        self._fit_cloud = None
        self.spec_hand = env.unwrapped.spec_hand
        self.observation_space = spaces.Dict({
            "points": spaces.Box(-np.inf, np.inf, (N_LOCAL_POINTS, 3), np.float32),
            "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.proposal: Grasp | None = None
        self._features = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.instructions is not None and not options:
            objects = self.env.unwrapped.objects
            object_id = objects[int(self._rng.integers(len(objects)))]
            asks = self.instructions.get(object_id) or [""]
            options = {"object": object_id, "instruction": asks[int(self._rng.integers(len(asks)))]}
        obs, info = self.env.reset(seed=seed, options=options)
        rng = self.env.unwrapped.np_random
        self._fit_cloud = self._cloud(obs)
        k = self._k = int(rng.integers(len(self.proposers)))
        key = (k, obs["object"], obs["instruction"])
        if self.deterministic and key in self._cache:
            self.proposal, self._features = self._cache[key]
        else:
            proposer = self.proposers[k]
            if isinstance(proposer, Agent):
                proposer.seed(int(rng.integers(2**31)))
                self.proposal = proposer.act(obs)
            else:
                self.proposal = proposer(obs)
            self._features = refiner_features(obs, self.proposal)
            if self.deterministic:
                self._cache[key] = (self.proposal, self._features)
        return self._copy(), {**info, "proposer": k}

    def step(self, action):
        if self.proposal is None:
            raise RuntimeError("call reset() before step()")
        residual = np.asarray(action, dtype=np.float64).reshape(-1)
        if residual.shape != (ACTION_DIM,):
            raise ValueError(f"action: a residual of {ACTION_DIM} values in [-1, 1], got shape {residual.shape}")
        grasp = apply_residual(self.proposal, residual, self.bounds)
        _, _, _, _, full = self.env.step(grasp)
        cost = fit_cost(grasp, *self._fit_cloud) if self.weights.fit else 0.0
        reward = self.weights.reward(full, np.clip(residual, -1, 1), len(self.spec_hand.fingers), cost)
        # a slim info: equal keys and shapes for every hand, so mixed-hand vector envs can stack it
        info = {"success": bool(full["success"]), "failure": full["failure"], "object": full["object"],
                "hand": self.spec_hand.name, "proposer": self._k, "n_fingers_touching": len(full.get("fingers_in_contact", ())),
                "max_penetration": float(full.get("max_penetration", 0.0))}
        return self._copy(), reward, True, False, info

    def _cloud(self, obs: dict):
        """(points, kd-tree) for the fit-cost hint: FIT_POINTS of the cloud (~3 mm apart on a 10 cm object,
        fine enough for a shaping term, 4x cheaper than all 8192), built once per object."""
        key = obs["object"]
        if key not in self._clouds:
            pts = np.asarray(obs["points"], np.float64)
            pts = pts[np.linspace(0, len(pts) - 1, min(FIT_POINTS, len(pts))).astype(int)]
            self._clouds[key] = (pts, cKDTree(pts))
        return self._clouds[key]

    def _copy(self) -> dict:
        return {k: v.copy() for k, v in self._features.items()}
