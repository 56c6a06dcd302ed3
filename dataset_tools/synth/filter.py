"""Physics filter: every candidate grasp goes through `env.step(grasp)`.

A grasp is kept when the env reports success (lifted 20 cm, held, see mg_env.physics) AND the
initial hand-object penetration reported by the env (`info["max_penetration"]`, PhysX contact
separation at the grasp pose) is below MAX_PENETRATION (3 mm; the env's own limit is 1 cm,
DexGraspNet uses 1 mm with exact SDFs). Grasp vectors are rounded to DECIMALS before the test, so
the stored vector, the tested vector and the conversation text are the same numbers.
"""
from __future__ import annotations

import numpy as np

from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.grasp import Grasp

MAX_PENETRATION = 0.003  # m
DECIMALS = 5  # 0.01 mm / 1e-5 rad
INFO_KEYS = ("success", "lift_height", "drift", "max_penetration", "n_contacts", "fingers_in_contact",
             "contact_links", "clipped_joints")


def rounded(g: Grasp) -> Grasp:
    v = np.round(np.asarray(g.to_vector(), dtype=np.float64), DECIMALS)
    return Grasp.from_vector(g.hand, v)


class PhysicsFilter:
    """One env (one SAPIEN scene) per filter; a fresh filter per shard keeps shards independent."""

    def __init__(self, hand: str, object_id: str, max_penetration: float = MAX_PENETRATION):
        self.env = MultiGraspEnv(hand=hand, objects=[object_id])
        self.env.reset(seed=0, options={"object": object_id})
        self.max_penetration = max_penetration
        self.n_tested = self.n_success = self.n_kept = 0

    def test(self, grasp: Grasp) -> tuple[bool, Grasp, dict]:
        g = rounded(grasp)
        g, _ = g.validated()
        g = rounded(g)
        _, reward, _, _, info = self.env.step(g)
        self.n_tested += 1
        self.n_success += int(reward > 0)
        keep = bool(info["success"]) and info["max_penetration"] <= self.max_penetration
        self.n_kept += int(keep)
        rec = {k: info[k] for k in INFO_KEYS if k in info}
        rec = {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in rec.items()}
        return keep, g, rec

    def close(self) -> None:
        self.env.close()
