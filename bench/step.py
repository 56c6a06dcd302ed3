"""Benchmark: wall time of `reset` and `env.step(grasp)` per hand at default settings.

    python bench/step.py [--trials 30] [--out bench/results/step.json]

Targets on a 2-core CPU: step median <= 100 ms (Allegro, Panda), <= 150 ms (Shadow);
reset to an already-seen object <= 50 ms. Steps are timed with metrics off (physics only) and with
the default metrics="placed" (penetration, contacts, Q1 of the grasp as placed).
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import mg_env
from mg_env.reference_grasps import good_grasps


def stats(xs: list[float]) -> dict:
    a = np.asarray(xs) * 1000
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "n": len(a)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--out", type=Path, default=Path("bench/results/step.json"))
    args = ap.parse_args()
    results = {"machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cpus",
               "physics": mg_env.PhysicsConfig().to_dict(), "hands": {}}
    rng = np.random.default_rng(0)
    for hand, (obj, grasp) in good_grasps().items():
        t = time.perf_counter()
        env = gym.make(mg_env.env_id(hand, obj), metrics=None)
        env_m = gym.make(mg_env.env_id(hand, obj), metrics="placed")
        env_m.reset(seed=0)
        make_s = time.perf_counter() - t
        t = time.perf_counter()
        env.reset(seed=0)
        first_reset = time.perf_counter() - t
        resets, steps, steps_m, successes = [], [], [], 0
        for k in range(args.trials):
            t = time.perf_counter()
            env.reset(seed=k)
            resets.append(time.perf_counter() - t)
            # jitter the reference grasp a little so that not every trial is identical
            g = mg_env.Grasp(hand, grasp.position + rng.normal(0, 0.002, 3), grasp.rotation, grasp.joints)
            t = time.perf_counter()
            _, reward, _, _, info = env.step(g)
            steps.append(time.perf_counter() - t)
            successes += int(reward)
            t = time.perf_counter()
            env_m.step(g)
            steps_m.append(time.perf_counter() - t)
        results["hands"][hand] = {
            "object": obj, "make_s": make_s, "first_reset_ms": first_reset * 1000,
            "reset_seen_object": stats(resets), "step": stats(steps), "step_with_metrics": stats(steps_m),
            "sim_steps_per_trial": info["sim_steps"], "success_rate": successes / args.trials,
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print("step: metrics=None (physics only); +metrics: metrics='placed' (the default)")
    print(f"{'hand':8s} {'step median':>12s} {'step p90':>9s} {'+metrics med':>13s} {'reset median':>13s} {'reset p90':>10s} {'sim steps':>9s} {'success':>8s}")
    for hand, r in results["hands"].items():
        print(f"{hand:8s} {r['step']['median_ms']:10.1f}ms {r['step']['p90_ms']:7.1f}ms {r['step_with_metrics']['median_ms']:11.1f}ms "
              f"{r['reset_seen_object']['median_ms']:11.2f}ms {r['reset_seen_object']['p90_ms']:8.2f}ms "
              f"{r['sim_steps_per_trial']:9d} {r['success_rate']:8.2f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
