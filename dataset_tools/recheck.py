"""Re-simulate a sample of a dataset's grasps in fresh envs: filtered grasps must still lift.

    python -m dataset_tools.recheck DIR [--per-hand 20] [--seed 0]

Each sampled grasp goes through `env.step` in a new `MultiGraspEnv` (a fresh SAPIEN scene, as a
user would load it). Anything below 100% means a grasp that passed the filter does not pass again:
a determinism bug. Writes DIR/recheck.json and prints a table.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mg_env.cache import atomic_write_json
from mg_env.grasp import Grasp
from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.cli import Parser, about, int_at_least, run
from mg_env.datasets import load_dataset


def recheck_grasps(grasps: list[tuple[str, str, Grasp]], per_hand: int = 20, seed: int = 0) -> dict:
    """Re-simulate `per_hand` random kept grasps of each hand in fresh envs. `grasps`: (grasp_id,
    object_id, Grasp) in dataset order; returns per hand n, success, failures."""
    if per_hand < 1 or seed < 0:
        raise ValueError(f"per_hand must be >= 1 and seed >= 0, got {per_hand}, {seed}")
    rng = np.random.default_rng(seed)
    out = {}
    for hand in sorted({g.hand for _, _, g in grasps}):
        pool = [item for item in grasps if item[2].hand == hand]
        sample = [pool[i] for i in sorted(rng.choice(len(pool), size=min(per_hand, len(pool)), replace=False))]
        failures = []
        for grasp_id, object_id, grasp in tqdm(sample, desc=f"recheck {hand}"):
            env = MultiGraspEnv(hand=hand, objects=[object_id], metrics=None)
            env.reset(seed=0)
            _, reward, _, _, info = env.step(grasp)
            env.close()
            if reward != 1.0:
                failures.append({"grasp_id": grasp_id, "lift_height": info["lift_height"],
                                 "drift": info["drift"], "max_penetration": info["max_penetration"]})
        out[hand] = {"n": len(sample), "success": (len(sample) - len(failures)) / max(1, len(sample)),
                     "failures": failures}
    return out


def recheck(root: str | Path, per_hand: int = 20, seed: int = 0) -> dict:
    """`recheck_grasps` on a finished dataset's grasps; writes DIR/recheck.json."""
    if per_hand < 1 or seed < 0:  # before loading the dataset
        raise ValueError(f"per_hand must be >= 1 and seed >= 0, got {per_hand}, {seed}")
    out = recheck_grasps([(g.grasp_id, g.object_id, g.grasp) for g in load_dataset(root).grasps], per_hand, seed)
    atomic_write_json(Path(root) / "recheck.json", out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("root", type=Path, help="a finished dataset folder (dataset_tools.build output)")
    ap.add_argument("--per-hand", type=int_at_least(1), default=20, help="grasps re-simulated per hand")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="which grasps are sampled")
    a = ap.parse_args(argv)
    with about("root"):  # not a (finished, unchanged) dataset
        load_dataset(a.root)
    res = recheck(a.root, a.per_hand, a.seed)
    print(f"{'hand':8s} {'sample':>6s} {'success':>8s}")
    for hand, r in res.items():
        print(f"{hand:8s} {r['n']:6d} {r['success']:8.2f}")
    print(json.dumps({h: [f["grasp_id"] for f in r["failures"]] for h, r in res.items()}))
    return 0


def cli() -> None:
    """Console entry point `mg-recheck`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
