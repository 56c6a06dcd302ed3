"""Physics filter: every candidate grasp goes through `env.step(grasp)`.

A grasp is kept exactly when the env reports success with its default test (held against loads in
six hand-frame directions, initial penetration <= `PhysicsConfig.max_initial_penetration`: one
rule for the env and the dataset, see mg_env.physics). Grasp vectors are rounded to DECIMALS
before the test, so the stored vector, the tested vector and the conversation text are the same
numbers.
"""
from __future__ import annotations

import numpy as np

from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.grasp import Grasp

DECIMALS = 5  # 0.01 mm / 1e-5 rad
INFO_KEYS = ("success", "failure", "lift_height", "drift", "rotation", "max_penetration", "n_contacts",
             "fingers_in_contact", "contact_links", "clipped_joints", "closed_grasp")


def rounded(g: Grasp) -> Grasp:
    v = np.round(np.asarray(g.to_vector(), dtype=np.float64), DECIMALS)
    return Grasp.from_vector(g.hand, v)


class PhysicsFilter:
    """One env (one SAPIEN scene) per filter; a fresh filter per shard keeps shards independent."""

    def __init__(self, hand: str, object_id: str, **env_kwargs):
        self.env = MultiGraspEnv(hand=hand, objects=[object_id], metrics=None, **env_kwargs)
        self.env.reset(seed=0, options={"object": object_id})
        self.n_tested = self.n_success = self.n_kept = 0

    def test(self, grasp: Grasp) -> tuple[bool, Grasp, dict]:
        g = rounded(grasp)
        g, _ = g.validated()
        g = rounded(g)
        _, reward, _, _, info = self.env.step(g)
        self.n_tested += 1
        self.n_success += int(reward > 0)
        keep = bool(info["success"])
        self.n_kept += int(keep)
        rec = {k: info[k] for k in INFO_KEYS if k in info}
        rec = {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in rec.items()}
        return keep, g, rec

    def close(self) -> None:
        self.env.close()
