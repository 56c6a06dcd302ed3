"""Time per grasp of each metric, per hand (medians over N grasps near one object).

    python bench/metrics.py [--object mug_000] [--n 20]

Writes bench/results/metrics.json and prints a table (milliseconds). The per-asset open3d scene
and the object point cloud are built once before timing (as in an env, where they are cached).
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mg_env.cli import Parser, int_at_least, run
from mg_env.hands import get_hand
from mg_env.hands.fk import TorchHand
from mg_env.metrics import (annotate_contacts, chamfer_cm, contact_text_detailed, contact_text_general,
                            grasp_metrics, object_query, penetration_cm, posed_hand, q1)
from mg_env.objects import load_asset


def make_grasps(spec, asset, n, seed=0):
    """Wrists on a shell around the object, approach direction towards its centre, random joints."""
    rng = np.random.default_rng(seed)
    r = 0.5 * float(np.linalg.norm(asset.extents))
    out = []
    for _ in range(n):
        R = Rotation.random(random_state=int(rng.integers(1 << 30)))
        d = rng.uniform(0.6, 1.2) * r  # some grasps touch, some penetrate, some miss
        pos = asset.center_mass - R.apply(np.asarray(spec.approach)) * d
        t = rng.uniform(0, 1)
        q = spec.closed_pose(np.asarray(spec.open_pose), 0.5 * t) if spec.name != "panda" else \
            np.asarray([rng.uniform(0.0, 0.08)])
        out.append(np.r_[pos, R.as_rotvec(), q])
    return out


def timed(fn, items):
    ts, outs = [], []
    for it in items:
        t0 = time.perf_counter()
        outs.append(fn(it))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3), outs


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--object", default="mug_000", help="the object the metrics are timed on")
    ap.add_argument("--n", type=int_at_least(1), default=20, help="grasps per hand")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "metrics.json"),
                    help="figures file (JSON)")
    args = ap.parse_args(argv)
    asset = load_asset(args.object)
    object_query(asset)  # build the cached scene and point cloud outside the timing
    results = {"object": args.object, "n_faces": int(len(asset.mesh.faces)), "n_grasps": args.n,
               "unit": "ms per grasp (median)", "machine": platform.processor() or platform.machine(),
               "torch_threads": torch.get_num_threads(), "hands": {}}
    for name in ("allegro", "shadow", "panda"):
        spec = get_hand(name)
        G = make_grasps(spec, asset, args.n)
        grasp_metrics(spec, G[0], asset)  # warm-up
        row = {}
        row["fk_points_numpy"], _ = timed(lambda g: posed_hand(spec, g), G)
        row["chamfer"], _ = timed(lambda g: chamfer_cm(g, g + np.r_[0.01, np.zeros(spec.grasp_dim - 1)], spec), G)
        row["penetration"], pens = timed(lambda g: penetration_cm(spec, g, asset), G)
        row["q1"], qs = timed(lambda g: q1(spec, g, asset), G)
        row["contacts_text"], _ = timed(
            lambda g: (lambda r: (contact_text_detailed(r), contact_text_general(r)))(
                annotate_contacts(posed_hand(spec, g), asset)), G)
        row["grasp_metrics"], ms = timed(lambda g: grasp_metrics(spec, g, asset), G)
        row["grasp_metrics_no_q1"], _ = timed(lambda g: grasp_metrics(spec, g, asset, with_q1=False), G)
        th = TorchHand(spec, device="cpu")
        Gt = torch.as_tensor(np.stack(G), dtype=torch.float32)
        th.surface_points(Gt)
        t0 = time.perf_counter()
        for _ in range(5):
            th.surface_points(Gt)
        row["torch_fk_points_batch_per_grasp"] = float((time.perf_counter() - t0) / 5 / len(G) * 1e3)
        row["_sample"] = {"penetration_cm_median": float(np.median(pens)), "q1_nonzero": int(np.sum(np.array(qs) > 0)),
                          "texts": sorted({m["contact_text_detailed"] for m in ms})[:3]}
        results["hands"][name] = row
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    cols = [k for k in next(iter(results["hands"].values())) if not k.startswith("_")]
    print(f"object {args.object} ({results['n_faces']} faces), {args.n} grasps, median ms per grasp")
    print(f"{'metric':34s}" + "".join(f"{h:>10s}" for h in results["hands"]))
    for c in cols:
        print(f"{c:34s}" + "".join(f"{results['hands'][h][c]:10.2f}" for h in results["hands"]))
    for h, row in results["hands"].items():
        print(h, row["_sample"])
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
