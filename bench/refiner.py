"""Throughput of the refiner's PPO loop against the env it drives: env-steps/s of the training loop
(agents/refiner/train.py: collection + PPO update, 2 env processes) vs 2 x (1 / median env.step) of one env,
for the rollout modes (`--rollout workers`: each process runs its episodes with a policy copy;
`overlap`: the same, with the learner's update running while the processes collect the next batch;
`lockstep`: one vector step per grasp).

    python bench/refiner.py [--hands panda allegro] [--objects 8] [--updates 6] [--out bench/results/refiner.json]
    python bench/refiner.py --dataset datasets/multigraspset_v1 --base 'retrieval:{"checkpoint": "R"}' \
        --leave-one-out --out bench/results/refiner_v1.json        # the v1 training setting (refiner_v2)

The reference is the raw `env.step(grasp)` of the same hand on the same objects (metrics off, as in
training), timed in this process on the base agent's proposals with the policy's initial exploration
noise. Trial times are heavy-tailed (a trial stops at its first failed check: 5 ms to 100 ms), and a
lock-step vector env waits for the slower of its trials, so the file also reports the lock-step
bound 2 / E[max(t1, t2)] estimated from the same timings; processes that never wait for each other are
bounded by 2 / E[t]. The loop is timed after a warm-up
pass in which every env process has loaded every object and cached most of its proposals (a
one-time cost per (object, instruction): the object's load, ~10 ms once its CoACD hulls are on
disk, and the base's proposal, ~0.1-0.2 s for retrieval with an instruction; reported separately). Wall times: run it on an otherwise idle machine.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mg_env.cli import Parser, int_at_least, run  # noqa: E402 - after the checkout is on the path


def step_times(hand: str, objects: list[str], args) -> np.ndarray:
    import gymnasium as gym

    import mg_env
    from agents.refiner.features import apply_residual
    from agents.refiner.train import make_base, train_instructions

    env = gym.make(mg_env.env_id(hand), objects=objects, metrics=None)
    base = make_base(args.bases[0], args)
    asks = train_instructions(args, hand, objects) or {}
    rng = np.random.default_rng(0)
    times = []
    for rep in range(4):  # the proposals with the policy's initial exploration noise, as in training
        for o in objects:
            mine = asks.get(o) or [""]
            obs, _ = env.reset(options={"object": o, "instruction": mine[rep % len(mine)]})
            g = apply_residual(base.act(obs), np.tanh(rng.normal(0.0, args.init_std, 7)))
            t = time.perf_counter()
            env.step(g)
            times.append(time.perf_counter() - t)
    env.close()
    return np.asarray(times)


def loop_rate(hand: str, objects: list[str], args, updates: int, rollout: str) -> tuple[float, float]:
    """env-steps/s of train.py's loop (collection + PPO update) with 2 env processes of `hand`."""
    import torch

    from agents.refiner.policy import RefinerPolicy
    from agents.refiner.train import Overlapped, collect_batch, make_envs, ppo_update

    args.hands, args.num_envs, args.rollout = [hand], 2, rollout
    t = time.perf_counter()
    envs = make_envs(args, objects)
    obs, _ = envs.reset(seed=0)
    policy = RefinerPolicy()
    opt = torch.optim.Adam(policy.parameters(), lr=args.lr, eps=1e-5)
    torch.set_num_threads(1)

    steps = []  # the loop's own env.step wall times (workers mode reports them)
    overlapped = Overlapped(envs, args)

    def one(update: int):
        nonlocal obs
        batch, obs, results = collect_batch(envs, policy, obs, args, update, overlapped)
        ppo_update(policy, opt, batch, args)
        steps.extend(r["step_s"] for r in results if "step_s" in r)
        return len(results)

    distinct = len(objects) * max(1, args.instructions_per_object)  # proposals per process
    for u in range(max(2, 3 * distinct // args.num_steps + 1)):  # warm-up: most proposals seen by both
        one(u)
    warm = time.perf_counter() - t
    steps.clear()
    t = time.perf_counter()
    n = sum(one(1000 + u) for u in range(updates))
    rate = n / (time.perf_counter() - t)
    overlapped.drain()
    envs.close()
    return rate, warm, np.asarray(steps)


def main(argv: list[str] | None = None) -> int:
    from agents.refiner.train import ROLLOUTS, Args, train_objects

    ap = Parser(description=__doc__)
    ap.add_argument("--hands", nargs="+", default=["panda", "allegro"], help="hands timed")
    ap.add_argument("--objects", type=int_at_least(1), default=8, help="train objects (train.py --n-objects)")
    ap.add_argument("--updates", type=int_at_least(1), default=6, help="timed updates of 2 x 32 grasps each")
    ap.add_argument("--rollouts", nargs="+", default=["workers", "lockstep"], choices=ROLLOUTS, help="modes timed")
    ap.add_argument("--dataset", default=Args.dataset, help="the base's data (train.py --dataset)")
    ap.add_argument("--base", default="retrieval", help="the base agent (a train.py --bases entry)")
    ap.add_argument("--leave-one-out", action="store_true", help="train.py --leave-one-out")
    ap.add_argument("--instructions-per-object", type=int_at_least(0), default=Args.instructions_per_object,
                    help="train.py --instructions-per-object")
    ap.add_argument("--out", default="bench/results/refiner.json", help="figures file (JSON)")
    a = ap.parse_args(argv)
    args = Args(n_objects=a.objects, dataset=a.dataset, bases=[a.base], leave_one_out=a.leave_one_out,
                instructions_per_object=a.instructions_per_object)
    objects = train_objects(args)
    res = {"command": "python bench/refiner.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
           "objects": objects, "hands": {}}
    for hand in a.hands:
        times = step_times(hand, objects, args)
        step = float(np.median(times))
        ideal = 2.0 / step
        # a lock-step vector env waits for the slower of its two trials: its best rate is 2 / E[max(t1, t2)];
        # processes that never wait for each other are bounded by 2 / E[t] (the mean, not the median)
        pairs = np.random.default_rng(1).choice(times, size=(10000, 2))
        bounds = {"lockstep": 2.0 / float(pairs.max(1).mean()), "workers": 2.0 / float(times.mean())}
        bounds["overlap"] = bounds["workers"]  # the same processes, with the learner's update overlapped
        r = {"median_env_step_s": step, "mean_env_step_s": float(times.mean()), "ideal_steps_per_s": ideal}
        for mode in a.rollouts:
            rate, warm, own = loop_rate(hand, objects, args, a.updates, mode)
            r[mode] = {"loop_steps_per_s": rate, "ratio": rate / ideal, "bound_steps_per_s": bounds[mode],
                       "bound_ratio": bounds[mode] / ideal, "ratio_to_bound": rate / bounds[mode], "warmup_s": warm}
            print(f"{hand} {mode}: median env.step {1000 * step:.1f} ms (mean {1000 * times.mean():.1f}) -> ideal "
                  f"{ideal:.1f} steps/s with 2 envs, bound {bounds[mode]:.1f}; PPO loop {rate:.1f} steps/s = "
                  f"{100 * rate / ideal:.0f} % of ideal, {100 * rate / bounds[mode]:.0f} % of the bound (warm-up {warm:.0f} s)")
            if len(own):  # the same ratio against the loop's own trials: the reference above is 32 trials in
                # this process, another draw of proposals and noise, so another mix of fast failures and full holds
                r[mode].update(loop_median_env_step_s=float(np.median(own)), loop_mean_env_step_s=float(own.mean()),
                               ratio_to_own_median=rate / (2.0 / float(np.median(own))),
                               ratio_to_own_mean=rate / (2.0 / float(own.mean())))
                print(f"  against the loop's own {len(own)} trials: median {1000 * np.median(own):.1f} ms (mean "
                      f"{1000 * own.mean():.1f}) -> {100 * r[mode]['ratio_to_own_median']:.0f} % of 2 / median, "
                      f"{100 * r[mode]['ratio_to_own_mean']:.0f} % of 2 / mean")
        res["hands"][hand] = r
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
