"""Two diagnostic agents with known answers, used to test the evaluation itself.

- `oracle`: returns the sample's ground-truth grasp (the evaluation hands it over as
  obs["ground_truth"] because this agent sets `needs_ground_truth`): CD 0 and the dataset's own
  success rate.
- `far`: an open hand 35 cm from the object, facing it: success 0 and a large CD.
"""
from __future__ import annotations

import numpy as np

from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from .base import Agent, hand_of, register_agent
from .common import grasp_facing


@register_agent("oracle")
class OracleAgent(Agent):
    needs_ground_truth = True

    def act(self, obs: dict) -> Grasp:
        hand = self.check_hand(hand_of(obs))
        if "ground_truth" not in obs:
            raise KeyError("oracle agent: obs has no 'ground_truth' (only agents.evaluate provides it)")
        return Grasp.from_vector(hand, np.asarray(obs["ground_truth"], dtype=np.float64))


@register_agent("far")
class FarAgent(Agent):
    """Options: distance (m, default 0.35): hand centre to object centre; within the env's
    +-0.5 m wrist range and far beyond any object of the library (the largest is ~30 cm)."""

    def __init__(self, distance: float = 0.35, seed: int = 0):
        if not 0.0 < float(distance) <= 0.4:
            raise ValueError(f"far agent: distance must be in (0, 0.4] m, got {distance}")
        self.distance = float(distance)
        self.seed(seed)

    def act(self, obs: dict) -> Grasp:
        spec = get_hand(self.check_hand(hand_of(obs)))
        centre = np.asarray(obs["points"], np.float64).mean(0)
        u = self.rng.normal(size=3)
        u /= np.linalg.norm(u)
        return grasp_facing(spec, centre + u * self.distance, -u, 0.0, np.asarray(spec.open_pose))
