"""Wrappers that give a MultiGrasp env the fixed-size Box observation standard RL libraries expect.

The env's observation is a Dict with text fields (`object`, `instruction`) and 8192-point clouds:
right for agents, unusable by e.g. Stable-Baselines3's MLP policies. `FlatObservation` keeps a
fixed subset of the points (the same indices every reset: open3d's samples are in random order,
so a stride is an unbiased subsample), the scale and the hand's one-hot, as one float32 vector:

    env = FlatObservation(gym.make("MultiGrasp-Panda-cube_4cm-v0"), n_points=256)
    env.observation_space      # Box(256 * 3 + 1 + MAX_HANDS,)

For grasp refinement (an action that corrects a base agent's grasp) see `agents.refiner.RefineEnv`,
whose Dict of Boxes flattens with gymnasium's own `FlattenObservation`.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .hands import MAX_HANDS


class FlatObservation(gym.ObservationWrapper):
    """[points (n_points x 3, object frame, m), scale, hand one-hot (MAX_HANDS)] as one vector."""

    def __init__(self, env: gym.Env, n_points: int = 256):
        super().__init__(env)
        total = env.observation_space["points"].shape[0]
        if not 1 <= int(n_points) <= total:
            raise ValueError(f"n_points must be in [1, {total}] (the env's cloud), got {n_points}")
        self.index = np.linspace(0, total - 1, int(n_points)).round().astype(int)
        size = 3 * len(self.index) + 1 + MAX_HANDS
        self.observation_space = spaces.Box(-1.0, 1.0, (size,), np.float32)

    def observation(self, obs: dict) -> np.ndarray:
        onehot = np.zeros(MAX_HANDS, np.float32)
        onehot[int(obs["hand"])] = 1.0
        return np.concatenate([np.asarray(obs["points"], np.float32)[self.index].reshape(-1),
                               np.asarray(obs["scale"], np.float32).reshape(1), onehot])
