"""What the geometric initial-penetration rule and the clear start change on a dataset (run by hand):

    python bench/penetration_rule.py [--dataset multigraspset_v1]

For every grasp: its stored (engine) initial penetration, the geometric one (mg_env.metrics.penetration.
initial_penetration) and whether the open hand 5 / 10 / 15 cm back along its approach is clear. No
physics: geometry only. Writes bench/results/penetration_rule.json and prints counts per hand.
"""
from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from mg_env.cli import machine, run

OUT = Path(__file__).parent / "results" / "penetration_rule.json"


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from mg_env.datasets import load_dataset
    from mg_env.grasp import Grasp
    from mg_env.metrics.penetration import initial_penetration
    from mg_env.objects import load_asset
    from mg_env.physics import PhysicsConfig
    from mg_env.protocols import start_distances

    ap = argparse.ArgumentParser(prog="python bench/penetration_rule.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="multigraspset_v1", help="dataset name or folder")
    a = ap.parse_args(argv)
    ph = PhysicsConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load_dataset(a.dataset)
    per_hand: dict[str, dict] = {}
    t0 = time.process_time()
    for r in tqdm(ds.grasps, unit="grasp"):
        g, asset = Grasp.from_vector(r.hand, r.vector), load_asset(r.object_id)
        geo = initial_penetration(r.hand, g, asset)
        q_open = g.spec.opened_pose(g.joints)
        approach = g.to_matrix()[:3, :3] @ np.asarray(g.spec.approach)
        starts = [initial_penetration(r.hand, Grasp(r.hand, g.position - approach * d, g.rotation, q_open), asset)
                  for d in start_distances(ph)]
        h = per_hand.setdefault(r.hand, {"grasps": 0, "over_rule_geometric": 0, "over_rule_stored": 0,
                                         "start_in_collision_5cm": 0, "clear_at": {}, "blocked": 0,
                                         "deepest_start_mm": 0.0, "deepest_geometric_mm": 0.0})
        h["grasps"] += 1
        h["over_rule_geometric"] += geo > ph.max_initial_penetration
        h["over_rule_stored"] += r.max_penetration > ph.max_initial_penetration
        h["deepest_geometric_mm"] = max(h["deepest_geometric_mm"], round(geo * 1e3, 2))
        if starts[0] > ph.approach_clearance:
            h["start_in_collision_5cm"] += 1
            h["deepest_start_mm"] = max(h["deepest_start_mm"], round(starts[0] * 1e3, 2))
            clear = next((d for d, s in zip(start_distances(ph), starts) if s <= ph.approach_clearance), None)
            if clear is None:
                h["blocked"] += 1
            else:
                key = f"{clear * 100:.0f} cm"
                h["clear_at"][key] = h["clear_at"].get(key, 0) + 1
    doc = {"dataset": a.dataset, "machine": machine(), "cpu_s_per_grasp": (time.process_time() - t0) / len(ds.grasps),
           "per_hand": per_hand, "command": "python bench/penetration_rule.py --dataset " + a.dataset}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(per_hand, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
