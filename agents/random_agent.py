"""`random`: the floor of Table 2. A hand facing the object from a random surface point, with
random joints within their limits. It reads the point cloud, ignores the instruction."""
from __future__ import annotations

import numpy as np

from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from .base import Agent, hand_of, register_agent
from .common import grasp_facing


@register_agent("random")
class RandomAgent(Agent):
    """Options:
    - standoff (m, default (0.0, 0.03)): how far out along the surface normal the hand centre sits;
      0-3 cm puts the palm on or just off the surface, where the fingers can reach the object.
    """

    def __init__(self, standoff: tuple[float, float] | list[float] = (0.0, 0.03), seed: int = 0):
        lo, hi = (float(x) for x in standoff)
        if not 0.0 <= lo <= hi <= 0.2:
            raise ValueError(f"random agent: standoff must be 0 <= lo <= hi <= 0.2 m, got {standoff}")
        self.standoff = (lo, hi)
        self.seed(seed)

    def act(self, obs: dict) -> Grasp:
        spec = get_hand(self.check_hand(hand_of(obs)))
        pts, nrm = np.asarray(obs["points"], np.float64), np.asarray(obs["normals"], np.float64)
        i = int(self.rng.integers(len(pts)))
        target = pts[i] + nrm[i] * self.rng.uniform(*self.standoff)
        direction = pts.mean(0) - target  # approach towards the object's centre
        lim = spec.joint_limits
        joints = self.rng.uniform(lim[:, 0], lim[:, 1])
        return grasp_facing(spec, target, direction, self.rng.uniform(-np.pi, np.pi), joints)
