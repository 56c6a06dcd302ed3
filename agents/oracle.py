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


@register_agent("reference")
class ReferenceAgent(Agent):
    """The hand-written reference grasp of each hand (mg_env.reference_grasps.good_grasps), moved by
    `shift` (m, along the wrist frame's `axis`): a deliberately spoiled base agent with a known fix,
    for testing refiners. Only for the reference object of each hand."""

    def __init__(self, shift: float = 0.0, axis: int = 0, seed: int = 0):
        from mg_env.reference_grasps import good_grasps

        if not abs(float(shift)) <= 0.1 or axis not in (0, 1, 2):
            raise ValueError(f"reference agent: shift within +-0.1 m and axis 0, 1 or 2; got {shift}, {axis}")
        self.grasps = good_grasps()
        self.hands = tuple(self.grasps)
        self.shift, self.axis = float(shift), int(axis)
        self.seed(seed)

    def act(self, obs: dict) -> Grasp:
        obj, g = self.grasps[self.check_hand(hand_of(obs))]
        if obs["object"] != obj:
            raise ValueError(f"reference agent: the {g.hand} reference grasp is for {obj!r}, not {obs['object']!r}")
        R = g.to_matrix()[:3, :3]
        return Grasp(g.hand, g.position + self.shift * R[:, self.axis], g.rotation, g.joints)
