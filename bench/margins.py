"""How many of a dataset's grasps flip their verdict under a tiny nudge (run by hand):

    python bench/margins.py [--dataset multigraspset_v2] [--per-hand 100] [--split train] [--seed 0]

For a seeded sample of grasps per hand: `env.step` of the stored grasp (does it still hold here?) and of
the grasp nudged once, by exactly NUDGE_POSITION in a random direction and NUDGE_ROTATION about a random
axis (the nudge that flipped 4-19 % of v1's verdicts). A dataset whose labels have a margin should
barely notice it. Writes bench/results/margins_<dataset>.json and prints a line per hand.
"""
from __future__ import annotations

import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from mg_env.cli import Parser, int_at_least, machine, run

OUT = Path(__file__).parent / "results"
NUDGE_POSITION = 0.0005  # m: half a millimetre, a quarter of the robust verdict's +-1 mm per axis
NUDGE_ROTATION = math.radians(0.5)  # rad: half a degree


def nudges(n: int, seed: int) -> list[dict]:
    """n nudges of fixed size: wrist offset NUDGE_POSITION, turn NUDGE_ROTATION, random directions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d, axis = rng.normal(size=3), rng.normal(size=3)
        out.append({"offset": NUDGE_POSITION * d / np.linalg.norm(d),
                    "turn": NUDGE_ROTATION * axis / np.linalg.norm(axis)})
    return out


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from mg_env.datasets import load_dataset
    from mg_env.envs.grasp_env import MultiGraspEnv
    from mg_env.robust import perturbed

    ap = Parser(prog="python bench/margins.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="multigraspset_v2", help="dataset name or folder")
    ap.add_argument("--per-hand", type=int_at_least(1), default=100, help="grasps sampled per hand")
    ap.add_argument("--split", default="train", choices=["train", "val", "test"], help="split to sample from")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="sample and nudge seed")
    a = ap.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load_dataset(a.dataset)
    rng = np.random.default_rng(a.seed)
    per_hand, t0 = {}, time.perf_counter()
    for hand in sorted({g.hand for g in ds.grasps}):
        rows = ds.select(hand=hand, split=a.split)
        rows = [rows[i] for i in sorted(rng.choice(len(rows), min(a.per_hand, len(rows)), replace=False))]
        envs: dict[str, MultiGraspEnv] = {}
        held = flipped = 0
        failures: dict[str, int] = {}
        for r, p in tqdm(list(zip(rows, nudges(len(rows), a.seed))), desc=hand, unit="grasp"):
            if r.object_id not in envs:
                envs[r.object_id] = MultiGraspEnv(hand=hand, objects=[r.object_id], metrics=None)
            env = envs[r.object_id]
            env.reset(seed=0, options={"object": r.object_id})
            ok = env.step(r.grasp)[4]["success"]
            env.reset(seed=0, options={"object": r.object_id})
            info = env.step(perturbed(r.grasp, p))[4]
            held += ok
            flipped += info["success"] != ok
            if ok and not info["success"]:
                failures[info["failure"]] = failures.get(info["failure"], 0) + 1
        for e in envs.values():
            e.close()
        n = len(rows)
        per_hand[hand] = {"grasps": n, "hold_here": held / n, "flip_under_nudge": flipped / n,
                          "nudged_failures": failures}
        print(f"{hand}: {n} grasps, hold here {held}/{n}, verdict flips under the nudge {flipped}/{n}")
    doc = {"command": " ".join(["python bench/margins.py", *(sys.argv[1:] if argv is None else argv)]), "dataset": str(a.dataset),
           "split": a.split, "seed": a.seed, "nudge": {"position_m": NUDGE_POSITION, "rotation_deg": 0.5},
           "machine": machine(), "wall_s": round(time.perf_counter() - t0, 1), "per_hand": per_hand}
    OUT.mkdir(exist_ok=True)
    path = OUT / f"margins_{Path(str(a.dataset)).name}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
