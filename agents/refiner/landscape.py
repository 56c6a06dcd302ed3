"""How the env's verdict changes around a base agent's proposals: what a local refiner can hope for.

    python -m agents.refiner.landscape --run outputs/v1/train_retrieval_loo --per-hand 50 --k 8 \
        --out docs/refiner_landscape.json

For each record of an evaluation run (`agents.evaluate` on a TRAIN or VAL split: its grasp, object,
instruction and seed) the grasp is judged again by `env.step` (the record's verdict must reproduce),
then with fixed residuals (`features.apply_residual`: closure along the synergy, a move along the
approach axis) and with K random residuals N(0, sigma) per dimension. It reports per hand:
- the success of each fixed residual (a global correction the refiner could learn from any object);
- `holds_kept`: the share of holding proposals that still hold under a random residual;
- `rescued_any`: the share of failing proposals that at least one of K random residuals makes hold
  (a ceiling for a refiner that knew which one, i.e. one that could ask physics at test time);
- `rescued_mean`: the share of failing proposals a random residual makes hold.
If a few millimetres flip verdicts both ways, the verdict near a proposal is not a smooth function of
what a refiner sees, and a deterministic correction can only move towards regions where holds are
more frequent. Never run it on the test split: it is a diagnosis, and test is for the final rows.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from mg_env.cache import atomic_write_json
from mg_env.cli import Parser, UsageError, about, float_in, int_at_least, make_folder, run
from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from ..evaluate import read_records
from .features import ACTION_DIM, apply_residual

FIXED = {  # name -> (closure, move along the approach axis), in residual units (features.RESIDUAL)
    "close +0.5": (0.5, 0.0),  # 0.15 rad more per finger joint (1.5 cm narrower Panda)
    "open 0.5": (-0.5, 0.0),
    "push 3 mm": (0.0, 0.1),  # 0.1 x 3 cm towards the object
    "back 3 mm": (0.0, -0.1),
}


def fixed_residual(hand: str, closure: float, approach: float) -> np.ndarray:
    a = np.zeros(ACTION_DIM)
    a[:3] = approach * np.asarray(get_hand(hand).approach)
    a[6] = closure
    return a


def probe_hand(hand: str, records: list[dict], k: int, sigma: float, seed: int) -> dict:
    """The landscape around each record's grasp of `hand` (module doc)."""
    import gymnasium as gym
    from tqdm import tqdm

    import mg_env

    env = gym.make(mg_env.env_id(hand), objects=sorted({r["object"] for r in records}), metrics=None)
    rng = np.random.default_rng(seed)
    base, again, fixed, rand = [], [], {n: [] for n in FIXED}, []
    for r in tqdm(records, desc=f"landscape {hand}", unit="proposal"):
        env.reset(seed=r["seed"], options={"object": r["object"], "instruction": r["instruction"]})
        g = Grasp.from_vector(hand, np.asarray(r["grasp"], dtype=np.float64))
        base.append(bool(r["success"]))
        again.append(bool(env.step(g)[-1]["success"]))
        for name, (closure, approach) in FIXED.items():
            fixed[name].append(bool(env.step(apply_residual(g, fixed_residual(hand, closure, approach)))[-1]["success"]))
        noise = np.clip(rng.normal(0.0, sigma, (k, ACTION_DIM)), -1.0, 1.0)
        rand.append([bool(env.step(apply_residual(g, a))[-1]["success"]) for a in noise])
    env.close()
    base, rand = np.asarray(base), np.asarray(rand, dtype=float)
    held, failed = rand[base], rand[~base]
    return {
        "n": len(records), "base_success": float(base.mean()), "reproduced": float(np.mean(np.asarray(again) == base)),
        "fixed": {n: float(np.mean(v)) for n, v in fixed.items()},
        "holds_kept": float(held.mean()) if len(held) else None,
        "rescued_any": float((failed.max(1) > 0).mean()) if len(failed) else None,
        "rescued_mean": float(failed.mean()) if len(failed) else None,
        "random_success": float(rand.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--run", required=True, help="an agents.evaluate output folder (records.jsonl) of a train or val split")
    ap.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"], help="hands probed")
    ap.add_argument("--per-hand", type=int_at_least(1), default=50, help="records per hand (the first ones)")
    ap.add_argument("--k", type=int_at_least(1), default=8, help="random residuals per proposal")
    ap.add_argument("--sigma", type=float_in(0.0), default=0.1, help="their std per residual dimension: 0.1 = 3 mm, "
                    "1.4 deg, 0.03 rad of closure (the refiner's initial exploration)")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="the random residuals' seed")
    ap.add_argument("--out", default="", help="write the figures here (JSON)")
    a = ap.parse_args(argv)
    folder = Path(a.run)
    if not (folder / "records.jsonl").is_file():
        raise UsageError(f"--run: {folder} has no records.jsonl (not an agents.evaluate output folder)")
    spec = json.loads((folder / "run.json").read_text()) if (folder / "run.json").exists() else {}
    if spec.get("split") == "test":
        raise UsageError(f"--run: {folder} is a test-split run; the landscape is a diagnosis for train or val runs")
    with about("--hands"):
        for h in a.hands:
            get_hand(h)
    if a.out:
        make_folder(Path(a.out).parent)
    records = read_records(folder / "records.jsonl")
    out = {"command": "python -m agents.refiner.landscape " + " ".join(argv if argv is not None else sys.argv[1:]),
           "run": str(folder), "k": a.k, "sigma": a.sigma, "hands": {}}
    for hand in a.hands:
        mine = [r for r in records if r["hand"] == hand][: a.per_hand]
        if mine:
            out["hands"][hand] = res = probe_hand(hand, mine, a.k, a.sigma, a.seed)
            print(hand, json.dumps(res))
    if a.out:
        atomic_write_json(a.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
