"""Physics filter: every candidate grasp goes through `env.step(grasp)`.

A grasp is kept exactly when the env reports success with its default test (held against loads in
six hand-frame directions, initial penetration <= `PhysicsConfig.max_initial_penetration`: one
rule for the env and the dataset, see mg_env.physics) and, with `robust_k` = K > 0, when it also
holds in all K perturbed trials of `mg_env.robust.robust_verdict` (a label with a margin: the
verdict then survives the last-bit differences between machines). The perturbations are seeded by
the grasp's own numbers (`grasp_seed`), so the same grasp meets the same perturbations everywhere.
Grasp vectors are rounded to `mg_env.grasp.DECIMALS` (`Grasp.rounded`, what the env judges) before the test,
so the stored vector, the tested vector and the conversation text are the same numbers.
"""
from __future__ import annotations

import zlib

import numpy as np

from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.grasp import DECIMALS, Grasp
from mg_env.metrics.penetration import initial_penetration
from mg_env.robust import robust_verdict

INFO_KEYS = ("success", "failure", "lift_height", "drift", "rotation", "max_penetration", "n_contacts",
             "fingers_in_contact", "contact_links", "clipped_joints", "closed_grasp")


def grasp_seed(g: Grasp) -> int:
    """A seed from the grasp's rounded numbers: equal grasps meet equal perturbations on any machine."""
    v = np.round(np.asarray(g.to_vector(), dtype=np.float64), DECIMALS)
    return zlib.crc32(g.hand.encode() + v.tobytes())


class PhysicsFilter:
    """One env (one SAPIEN scene) per filter; a fresh filter per shard keeps shards independent."""

    def __init__(self, hand: str, object_id: str, robust_k: int = 0, **env_kwargs):
        if isinstance(robust_k, bool) or not isinstance(robust_k, (int, np.integer)) or robust_k < 0:
            raise ValueError(f"PhysicsFilter: robust_k must be an integer >= 0 (0: one trial), got {robust_k!r}")
        self.env = MultiGraspEnv(hand=hand, objects=[object_id], metrics=None, **env_kwargs)
        self.env.reset(seed=0, options={"object": object_id})
        self.robust_k = int(robust_k)
        self.n_tested = self.n_success = self.n_kept = 0

    def prepared(self, grasp: Grasp) -> Grasp:
        """The grasp exactly as `test` hands it to the env: validated (rounded, joints clipped), rounded."""
        g, _ = grasp.validated()
        return g.rounded()

    def placeable(self, grasp: Grasp) -> bool:
        """The env's first check without a trial: the initial penetration it will measure
        (`mg_env.metrics.penetration.initial_penetration` of the prepared grasp) within
        `PhysicsConfig.max_initial_penetration` of this env. A grasp that fails it fails the trial
        with "initial penetration", so the generators skip it instead of spending a test on it."""
        depth = initial_penetration(self.env.spec_hand, self.prepared(grasp), self.env.asset)
        return depth <= self.env.physics.max_initial_penetration

    def test(self, grasp: Grasp) -> tuple[bool, Grasp, dict]:
        g = self.prepared(grasp)
        _, reward, _, _, info = self.env.step(g)
        self.n_tested += 1
        self.n_success += int(reward > 0)
        keep = bool(info["success"])
        rec = {k: info[k] for k in INFO_KEYS if k in info}
        rec = {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in rec.items()}
        if keep and self.robust_k:  # all-or-nothing: stop at the first perturbed trial that drops it
            rv = robust_verdict(self.env, g, k=self.robust_k, seed=grasp_seed(g), stop_on_failure=True)
            keep = all(rv["held"]) and len(rv["held"]) == self.robust_k
            rec["robustness"], rec["robust_trials"] = rv["robustness"], len(rv["held"])
            if not keep:
                rec["success"] = False
                rec["failure"] = f"not robust: {rv['failures'][-1]}"
        self.n_kept += int(keep)
        return keep, g, rec

    def close(self) -> None:
        self.env.close()
