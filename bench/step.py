"""Benchmark: wall time of `reset` and `env.step(grasp)` per hand at default settings.

    python bench/step.py [--trials 30] [--out bench/results/step.json]

Targets on a 2-core CPU: step median <= 100 ms (Allegro, Panda), <= 150 ms (Shadow);
reset to an already-seen object <= 50 ms. Steps are timed with metrics off (physics only) and with
the default metrics="placed" (penetration, contacts, Q1 of the grasp as placed), for the default
protocol "hold" and for the legacy "lift" (the cost of the honest test), and the default trial in
the second engine, MuJoCo (`engine="mujoco"`, mg_env/engines/mujoco.py). Grasps that fail before
the loads (the reference spoiled: far away, open, wrist inside) are timed too: their trial stops
after closing. Each figure is given as
wall time and as the CPU time of this process (`time.process_time`), which other processes on a
busy machine do not inflate.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import mg_env
from mg_env.cli import Parser, int_at_least, run
from mg_env.protocols import failure_kind
from mg_env.reference_grasps import SPOILERS, good_grasps


def stats(xs: list[float], cpu: list[float] | None = None) -> dict:
    a = np.asarray(xs) * 1000
    out = {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "n": len(a)}
    if cpu is not None:
        out["cpu_median_ms"] = float(np.median(np.asarray(cpu) * 1000))
    return out


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--trials", type=int_at_least(1), default=30, help="timed trials per hand")
    ap.add_argument("--out", type=Path, default=Path("bench/results/step.json"), help="figures file (JSON)")
    args = ap.parse_args(argv)
    results = {"machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cpus",
               "physics": mg_env.PhysicsConfig().to_dict(), "hands": {}}
    rng = np.random.default_rng(0)
    for hand, (obj, grasp) in good_grasps().items():
        t = time.perf_counter()
        env = gym.make(mg_env.env_id(hand, obj), metrics=None)
        env_m = gym.make(mg_env.env_id(hand, obj), metrics="placed")
        env_lift = gym.make(mg_env.env_id(hand, obj), metrics=None, protocol="lift")
        env_m.reset(seed=0)
        env_lift.reset(seed=0)
        env_mj = gym.make(mg_env.env_id(hand, obj), metrics=None, engine="mujoco")
        env_mj.reset(seed=0)
        make_s = time.perf_counter() - t
        t = time.perf_counter()
        env.reset(seed=0)
        first_reset = time.perf_counter() - t
        resets, successes, successes_mj = [], 0, 0
        times = {k: ([], []) for k in ("step", "step_with_metrics", "step_lift", "step_mujoco")}
        for k in range(args.trials):
            t = time.perf_counter()
            env.reset(seed=k)
            resets.append(time.perf_counter() - t)
            # jitter the reference grasp a little so that not every trial is identical
            g = mg_env.Grasp(hand, grasp.position + rng.normal(0, 0.002, 3), grasp.rotation, grasp.joints)
            for key, e in (("step", env), ("step_with_metrics", env_m), ("step_lift", env_lift), ("step_mujoco", env_mj)):
                (_, reward, _, _, inf), wall, cpu = timed(lambda: e.step(g))
                times[key][0].append(wall)
                times[key][1].append(cpu)
                if key == "step":
                    successes, info = successes + int(reward), inf
                successes_mj += int(reward) if key == "step_mujoco" else 0
        failing = {}
        for name, spoil in SPOILERS.items():  # metrics off, as "step"
            runs = [timed(lambda: env.step(spoil(grasp))) for _ in range(max(3, args.trials // 5))]
            failing[name] = {**stats([w for _, w, _ in runs], [c for _, _, c in runs]),
                             "failure": failure_kind(runs[0][0][4]["failure"]), "sim_steps": runs[0][0][4]["sim_steps"]}
        results["hands"][hand] = {
            "object": obj, "make_s": make_s, "first_reset_ms": first_reset * 1000,
            "reset_seen_object": stats(resets), **{k: stats(*v) for k, v in times.items()},
            "sim_steps_per_trial": info["sim_steps"], "success_rate": successes / args.trials,
            "mujoco_success_rate": successes_mj / args.trials, "failing": failing,
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print("step: protocol 'hold' (default), metrics=None; +metrics: metrics='placed' (the default); "
          "lift: legacy protocol, metrics=None; mujoco: 'hold' in MuJoCo, metrics=None. Wall / CPU medians.")
    print(f"{'hand':8s} {'step':>17s} {'+metrics':>17s} {'lift':>17s} {'mujoco':>17s} {'reset':>9s} {'sim steps':>9s} {'success':>8s} {'mujoco':>7s}")
    for hand, r in results["hands"].items():
        cols = " ".join(f"{r[k]['median_ms']:6.1f} / {r[k]['cpu_median_ms']:5.1f}ms"
                        for k in ("step", "step_with_metrics", "step_lift", "step_mujoco"))
        print(f"{hand:8s} {cols} {r['reset_seen_object']['median_ms']:7.2f}ms {r['sim_steps_per_trial']:9d} "
              f"{r['success_rate']:8.2f} {r['mujoco_success_rate']:7.2f}")
    for hand, r in results["hands"].items():
        print(f"{hand:8s} failing: " + "; ".join(f"{k}: {v['median_ms']:.1f} / {v['cpu_median_ms']:.1f}ms, "
                                                  f"{v['sim_steps']} sim steps ({v['failure']})" for k, v in r["failing"].items()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
