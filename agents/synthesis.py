"""`synthesis`: our own grasp synthesis run at test time, with no instruction (the paper's
DexGraspNet and Contact-GraspNet rows): an upper bound on physics, a lower bound on intention.

- Allegro, Shadow: `dataset_tools.synth.optimizer.DexOptimizer` (DexGraspNet-style energy), one
  batch per (object, hand), ranked by energy among the hands that pass its gates.
- Panda: `dataset_tools.synth.gripper.AntipodalSampler` (collision-checked antipodal pairs).
Neither runs the physics filter the dataset build runs: that would be judging with the judge.

Both read the object's mesh (load_asset(obs["object"])), as DexGraspNet and the dataset build do,
not only the point cloud: state this next to its row. The candidates of an (object, hand) are made
once, with a seed from (seed, object, hand), and each sample draws one of the best `top_k` with the
per-sample seed, so a grasp depends only on its sample. `stats()` reports the CPU time spent
generating (seconds per candidate and per batch), the figure to quote as its time per grasp.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np

from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from .base import Agent, hand_of, register_agent
from .common import grasp_facing

DEX_HANDS = ("allegro", "shadow")


@register_agent("synthesis")
class SynthesisAgent(Agent):
    """Options:
    - batch (32): hands optimised together per (object, hand); half the build's 64, since only
      a few of the best are used at test time;
    - steps (300): the build's budget (DexGraspNet's 6000 is a GPU budget);
    - top_k (4): a sample draws one of the k lowest-energy candidates (k = 1 would repeat one grasp);
    - panda_candidates (16): antipodal grasps sampled per object (each collision-checked).
    """

    hands = ("allegro", "shadow", "panda")

    def __init__(self, batch: int = 32, steps: int = 300, top_k: int = 4, panda_candidates: int = 16,
                 seed: int = 0, device: str | None = "cpu"):
        for name, v in (("batch", batch), ("steps", steps), ("top_k", top_k), ("panda_candidates", panda_candidates)):
            if int(v) < 1:
                raise ValueError(f"synthesis agent: {name} must be >= 1, got {v}")
        self.batch, self.steps, self.top_k = int(batch), int(steps), int(top_k)
        self.panda_candidates, self.base_seed, self.device = int(panda_candidates), int(seed), device
        self._optimisers: dict = {}
        self._cache: dict[tuple[str, str], list[np.ndarray]] = {}
        self._stats = {"batches": 0, "candidates": 0, "cpu_s": 0.0, "fallbacks": 0}
        self.seed(seed)

    def _seed_for(self, object_id: str, hand: str) -> int:
        h = hashlib.sha256(f"{self.base_seed}:{object_id}:{hand}".encode()).digest()
        return int.from_bytes(h[:4], "little")

    def candidates(self, object_id: str, hand: str) -> list[np.ndarray]:
        """Grasp vectors for (object, hand), best first (made once, then cached)."""
        key = (object_id, hand)
        if key in self._cache:
            return self._cache[key]
        from mg_env.objects import load_asset

        asset = load_asset(object_id)
        seed = self._seed_for(object_id, hand)
        t0 = time.process_time()
        if hand in DEX_HANDS:
            from dataset_tools.synth.optimizer import DexOptimizer, OptimConfig

            if hand not in self._optimisers:
                self._optimisers[hand] = DexOptimizer(hand, OptimConfig(batch=self.batch, steps=self.steps),
                                                      device=self.device)
            res = self._optimisers[hand].run(asset, seed=seed)
            energy = np.asarray(res["energy"]["total"], dtype=np.float64)
            ok = np.asarray(res["selected"], dtype=bool)
            order = np.lexsort((energy, ~ok))  # gated hands first, each group by energy
            out = [np.asarray(res["grasps"][i], dtype=np.float64) for i in order]
            self._stats["candidates"] += len(res["grasps"])
        else:
            from dataset_tools.synth.gripper import AntipodalSampler

            grasps = AntipodalSampler().sample(asset, self.panda_candidates, np.random.default_rng(seed))
            out = [g.to_vector().astype(np.float64) for g in grasps]
            self._stats["candidates"] += len(out)
        self._stats["batches"] += 1
        self._stats["cpu_s"] += time.process_time() - t0
        self._cache[key] = out
        return out

    def act(self, obs: dict) -> Grasp:
        hand = self.check_hand(hand_of(obs))
        cands = self.candidates(str(obs["object"]), hand)
        if not cands:  # the sampler found no collision-free pair (large objects): a plain open approach
            self._stats["fallbacks"] += 1
            spec = get_hand(hand)
            pts = np.asarray(obs["points"], np.float64)
            c = pts.mean(0)
            top = c + np.array([0.0, 0.0, np.ptp(pts[:, 2]) / 2])
            return grasp_facing(spec, top, c - top - [0, 0, 1e-3], 0.0, np.asarray(spec.open_pose))
        i = int(self.rng.integers(min(self.top_k, len(cands))))
        return Grasp.from_vector(hand, cands[i])

    def stats(self) -> dict:
        s = dict(self._stats)
        s["cpu_s_per_candidate"] = s["cpu_s"] / s["candidates"] if s["candidates"] else None
        s["cpu_s_per_batch"] = s["cpu_s"] / s["batches"] if s["batches"] else None
        return s
