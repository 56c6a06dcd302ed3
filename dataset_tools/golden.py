"""Golden verdicts: grasps whose verdict must be the same on every machine, for the cross-machine test.

    python -m dataset_tools.golden --per-hand 100 --out tests/fixtures/golden_verdicts.json

Per hand: dataset grasps (v1, pinned objects) and spoiled ones (the wrist 3 cm off, or 2 cm into the
object), each judged by the plain step and by the robust verdict (K = ROBUST_K). A grasp is
"holds" when all K perturbed trials and the plain trial hold, "fails" when none does, else "near"
(near a threshold: reported by the test, not asserted). Written atomically; one run is minutes.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from mg_env.cli import int_at_least, machine, run

HANDS = ("allegro", "shadow", "panda")


def candidates(dataset: str, hand: str, n: int, rng: np.random.Generator) -> list[tuple[str, str, np.ndarray]]:
    """(kind, object, grasp vector): about 2/3 dataset grasps, 1/3 spoiled copies of others."""
    import warnings

    from mg_env.datasets import load_dataset
    from mg_env.grasp import Grasp
    from mg_env.objects.pinned import pinned_index

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = [g for g in load_dataset(dataset).grasps if g.hand == hand and g.object_id in pinned_index()]
    pick = rng.choice(len(rows), size=min(n, len(rows)), replace=False)
    out = []
    for j, i in enumerate(pick):
        r = rows[int(i)]
        g = Grasp.from_vector(hand, r.vector)
        if j % 3 == 2:  # spoiled: the wrist 3 cm off sideways, or 2 cm along its approach (into the object)
            approach = g.to_matrix()[:3, :3] @ np.asarray(g.spec.approach)
            side = np.cross(approach, rng.normal(size=3))
            shift = 0.03 * side / np.linalg.norm(side) if j % 2 else 0.02 * approach
            out.append(("spoiled", r.object_id, np.r_[g.position + shift, g.rotation, g.joints]))
        else:
            out.append(("dataset", r.object_id, np.asarray(r.vector, dtype=np.float64)))
    return out


def judge(hand: str, items: list[tuple[str, str, np.ndarray]], k: int) -> list[dict]:
    import gymnasium as gym
    from tqdm import tqdm

    import mg_env  # noqa: F401
    from mg_env.robust import robust_verdict

    env = gym.make(f"MultiGrasp-{hand.capitalize()}-v0", objects=sorted({o for _, o, _ in items}), metrics=None)
    out = []
    for kind, obj, v in tqdm(items, desc=hand, unit="grasp"):
        env.reset(options={"object": obj})
        info = env.step(v)[4]
        r = robust_verdict(env, v, k=k, seed=0)
        held = sum(r["held"]) + bool(info["success"])
        label = "holds" if held == k + 1 else "fails" if held == 0 else "near"
        out.append({"hand": hand, "object": obj, "kind": kind, "grasp": [float(x) for x in v], "label": label,
                    "success": bool(info["success"]), "failure": info["failure"], "robustness": r["robustness"],
                    "geometry": info["geometry"], "max_penetration": info["max_penetration"], "drift": info["drift"]})
    env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    from mg_env.cache import atomic_write_json
    from mg_env.physics import ROBUST_K

    ap = argparse.ArgumentParser(prog="python -m dataset_tools.golden", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="multigraspset_v1", help="dataset the grasps come from")
    ap.add_argument("--per-hand", type=int_at_least(1), default=100, help="grasps per hand")
    ap.add_argument("--hands", nargs="+", default=list(HANDS), choices=HANDS, help="hands")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="which grasps")
    ap.add_argument("--out", default="tests/fixtures/golden_verdicts.json", help="JSON file to write")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    grasps = []
    for hand in a.hands:
        grasps += judge(hand, candidates(a.dataset, hand, a.per_hand, rng), ROBUST_K)
    counts = {h: {l: sum(g["hand"] == h and g["label"] == l for g in grasps) for l in ("holds", "fails", "near")}
              for h in a.hands}
    atomic_write_json(a.out, {"k": ROBUST_K, "dataset": a.dataset, "seed": a.seed, "counts": counts,
                              "machine": machine(), "grasps": grasps})
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
