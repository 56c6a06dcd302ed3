"""Synthesis throughput on this machine: accepted grasps per minute per CPU core per hand, and
energy-evaluation throughput of the dexterous optimiser (hands/s). Small by default.

    python bench/synth.py [--objects cube_6cm mug_000] [--k 3] [--batch 32] [--steps 150]

Runs single-threaded (torch.set_num_threads(1), one process = one core) and writes
bench/results/synth.json.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataset_tools.build import run_shard  # noqa: E402


def energy_throughput(hand: str, batch: int, reps: int = 5) -> dict:
    from mg_env.objects import load_asset
    from dataset_tools.synth.optimizer import DexOptimizer, OptimConfig

    opt = DexOptimizer(hand, OptimConfig(batch=batch), device="cpu")
    asset = load_asset("cube_6cm")
    obj = opt.object_field(asset)
    g = opt.initial(asset, np.random.default_rng(0))
    c = torch.zeros(batch, opt.cfg.n_contacts, dtype=torch.long)
    opt.energy(g, c, obj)
    t = time.perf_counter()
    for _ in range(reps):
        opt.energy(g, c, obj)
    fwd = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    for _ in range(reps):
        gg = g.clone().requires_grad_(True)
        torch.autograd.grad(opt.energy(gg, c, obj)["total"].sum(), gg)
    fb = (time.perf_counter() - t) / reps
    return {"batch": batch, "forward_hands_per_s": batch / fwd, "forward_backward_hands_per_s": batch / fb}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", nargs="+", default=["cube_6cm", "mug_000"])
    ap.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"])
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "synth.json"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    params = {"batch": a.batch, "steps": a.steps}
    res = {"machine": {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
                       "cores_used": 1}, "params": {**params, "k": a.k, "objects": a.objects}, "per_hand": {},
           "energy_eval": {}}
    with tempfile.TemporaryDirectory() as d:
        for hand in a.hands:
            t = time.perf_counter()
            shards = [run_shard(o, hand, a.k, 0, d, params) for o in a.objects]
            wall = time.perf_counter() - t
            kept = sum(s["n_kept"] for s in shards)
            tested = sum(s["n_tested"] for s in shards)
            res["per_hand"][hand] = {
                "accepted": kept, "tested": tested, "candidates": sum(s["n_candidates"] for s in shards),
                "acceptance": kept / tested if tested else 0.0, "wall_s": wall,
                "accepted_per_min_per_core": kept / wall * 60,
                "time_split_s": {k: sum(s["time"][k] for s in shards) for k in ("generate", "filter", "annotate")}}
            print(hand, json.dumps(res["per_hand"][hand]))
    for hand in ("allegro", "shadow"):
        if hand in a.hands:
            res["energy_eval"][hand] = energy_throughput(hand, a.batch)
            print(hand, "energy", json.dumps(res["energy_eval"][hand]))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
