"""Benchmark: wall time of `reset` and `env.step(grasp)` per hand at default settings.

    python bench/step.py [--trials 30] [--out bench/results/step.json]

Targets on a 2-core CPU: step median <= 100 ms (Allegro, Panda), <= 150 ms (Shadow);
reset to an already-seen object <= 50 ms. Steps are timed with metrics off (physics only) and with
the default metrics="placed" (penetration, contacts, Q1 of the grasp as placed), for the default
protocol "hold" and for the legacy "lift" (the cost of the honest test), and the default trial in
the second engine, MuJoCo (`engine="mujoco"`, mg_env/engines/mujoco.py), and the default trial with every
load run for its full load_time ("full loads": `load_settle_speed=0`, the judge before the settled-load
exit), and the robust verdict (`mg_env.robust.robust_verdict`, K = ROBUST_K) as a multiple of one step.
Then the same comparison on dataset grasps (`--dataset-grasps` seeded test grasps of multigraspset_v2 per
hand, each judged once per engine: PhysX, PhysX with full loads, MuJoCo), with their verdicts' agreement.
Grasps that fail before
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
from mg_env.physics import ROBUST_K
from mg_env.reference_grasps import SPOILERS, good_grasps
from mg_env.robust import robust_verdict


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


def dataset_timings(n: int, dataset: str = "multigraspset_v2") -> dict:
    """Per hand: `n` seeded test grasps of `dataset`, each judged by PhysX, by PhysX with full loads and by
    MuJoCo (one env each, metrics off); CPU and wall medians and how often the verdicts agree."""
    import warnings

    from mg_env.datasets import load_dataset
    from mg_env.metrics.penetration import collision_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = [g for g in load_dataset(dataset).grasps if g.split == "test"]
    rng, out = np.random.default_rng(0), {}
    for hand in ("allegro", "shadow", "panda"):
        mine = [g for g in rows if g.hand == hand]
        pick = [mine[int(i)] for i in rng.choice(len(mine), size=min(n, len(mine)), replace=False)]
        objects = sorted({g.object_id for g in pick})
        engines = {"physx": {}, "physx_full_loads": {"physics": {"load_settle_speed": 0.0}}, "mujoco": {"engine": "mujoco"}}
        envs = {k: gym.make(f"MultiGrasp-{hand.capitalize()}-v0", objects=objects, metrics=None, **kw) for k, kw in engines.items()}
        for obj in objects:  # the object's collision model is built once, on its first trial: not timed
            envs["physx"].reset(options={"object": obj})
            collision_model(envs["physx"].unwrapped.asset)
        times = {k: ([], []) for k in envs}
        verdicts = {k: [] for k in envs}
        for g in pick:
            for k, e in envs.items():
                e.reset(options={"object": g.object_id})
                (_, reward, _, _, _), wall, cpu = timed(lambda: e.step(np.asarray(g.vector)))
                times[k][0].append(wall)
                times[k][1].append(cpu)
                verdicts[k].append(bool(reward))
        out[hand] = {"n": len(pick), **{k: stats(*v) for k, v in times.items()},
                     "success_rate": {k: float(np.mean(v)) for k, v in verdicts.items()},
                     "same_verdict_full_loads": int(np.sum(np.equal(verdicts["physx"], verdicts["physx_full_loads"]))),
                     "same_verdict_mujoco": int(np.sum(np.equal(verdicts["physx"], verdicts["mujoco"])))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--trials", type=int_at_least(1), default=30, help="timed trials per hand")
    ap.add_argument("--dataset-grasps", type=int_at_least(0), default=40,
                    help="multigraspset_v2 test grasps per hand timed in each engine (0: none)")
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
        env_full = gym.make(mg_env.env_id(hand, obj), metrics=None, physics={"load_settle_speed": 0.0})
        env_full.reset(seed=0)
        make_s = time.perf_counter() - t
        t = time.perf_counter()
        env.reset(seed=0)
        first_reset = time.perf_counter() - t
        resets, successes, successes_mj = [], 0, 0
        times = {k: ([], []) for k in ("step", "step_with_metrics", "step_lift", "step_mujoco", "step_full_loads")}
        for k in range(args.trials):
            t = time.perf_counter()
            env.reset(seed=k)
            resets.append(time.perf_counter() - t)
            # jitter the reference grasp a little so that not every trial is identical
            g = mg_env.Grasp(hand, grasp.position + rng.normal(0, 0.002, 3), grasp.rotation, grasp.joints)
            for key, e in (("step", env), ("step_with_metrics", env_m), ("step_lift", env_lift), ("step_mujoco", env_mj),
                           ("step_full_loads", env_full)):
                (_, reward, _, _, inf), wall, cpu = timed(lambda: e.step(g))
                times[key][0].append(wall)
                times[key][1].append(cpu)
                if key == "step":
                    successes, info = successes + int(reward), inf
                successes_mj += int(reward) if key == "step_mujoco" else 0
        robust = [timed(lambda: robust_verdict(env, grasp, k=ROBUST_K, seed=k)) for k in range(max(3, args.trials // 5))]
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
            f"robust_k{ROBUST_K}": {**stats([w for _, w, _ in robust], [c for _, _, c in robust]),
                                    "robustness": float(np.mean([r["robustness"] for r, _, _ in robust]))},
        }
    if args.dataset_grasps:
        results["dataset_grasps"] = dataset_timings(args.dataset_grasps)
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
        rb, st = r[f"robust_k{ROBUST_K}"], r["step"]
        print(f"{hand:8s} full loads {r['step_full_loads']['median_ms']:.1f} / {r['step_full_loads']['cpu_median_ms']:.1f}ms; "
              f"robust K={ROBUST_K} {rb['median_ms']:.0f} / {rb['cpu_median_ms']:.0f}ms = "
              f"{rb['cpu_median_ms'] / st['cpu_median_ms']:.1f} x step (CPU)")
    for hand, r in results.get("dataset_grasps", {}).items():
        print(f"{hand:8s} {r['n']} v2 test grasps, CPU medians: PhysX {r['physx']['cpu_median_ms']:.1f}ms, full loads "
              f"{r['physx_full_loads']['cpu_median_ms']:.1f}ms, MuJoCo {r['mujoco']['cpu_median_ms']:.1f}ms; verdicts "
              f"PhysX = full loads {r['same_verdict_full_loads']}/{r['n']}, PhysX = MuJoCo {r['same_verdict_mujoco']}/{r['n']}")
    for hand, r in results["hands"].items():
        print(f"{hand:8s} failing: " + "; ".join(f"{k}: {v['median_ms']:.1f} / {v['cpu_median_ms']:.1f}ms, "
                                                  f"{v['sim_steps']} sim steps ({v['failure']})" for k, v in r["failing"].items()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
