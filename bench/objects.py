"""Object library benchmark (run by hand): python bench/objects.py [--n 6]

For a few objects of several categories, in a fresh cache directory:
  generate   - build the mesh from the category declaration (parts + manifold union + labels)
  coacd      - first CoACD decomposition (FAST params, mg_env.objects.collision.COACD_PARAMS)
  load       - load_asset() with a cleared in-process cache: mesh + hulls read from disk
  pc         - 8192-point cloud with normals and part labels (open3d), first call on the asset
Writes bench/results/objects.json and prints a table with the medians.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mg_env.cli import Parser, int_at_least, run  # noqa: E402 - after the checkout is on the path (reads no cache)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--n", type=int_at_least(1), default=6, help="objects, one per category")
    ap.add_argument("--cache", default=None, help="cache dir (default: a fresh temp dir)")
    args = ap.parse_args(argv)
    os.environ["MG_ENV_CACHE"] = args.cache or tempfile.mkdtemp(prefix="mg_bench_")
    import mg_env.objects as O
    from mg_env.objects.procedural import cached_generate

    cats = ["mug", "kettle", "wine_glass", "spray_bottle", "hammer", "bowl", "bottle", "frying_pan"]
    ids = [f"{c}_{i:03d}" for i, c in enumerate(cats)][: args.n]
    rows = []
    for oid in ids:
        cat, idx = oid.rsplit("_", 1)
        t = time.perf_counter(); mesh, _, _ = cached_generate(cat, int(idx)); t_gen = time.perf_counter() - t
        O.load_asset.cache_clear()
        a = O.load_asset(oid)
        t = time.perf_counter(); hulls = a.collision_hulls; t_coacd = time.perf_counter() - t
        O.load_asset.cache_clear()
        t = time.perf_counter(); b = O.load_asset(oid); assert b.hulls is not None; t_load = time.perf_counter() - t
        t = time.perf_counter(); b.point_cloud(8192, seed=0); t_pc = time.perf_counter() - t
        rows.append(dict(object_id=oid, faces=len(mesh.faces), hulls=len(hulls), generate_s=t_gen, coacd_s=t_coacd,
                         load_cached_s=t_load, point_cloud_s=t_pc, load_plus_pc_s=t_load + t_pc))
        print(f"{oid:18s} {len(mesh.faces):5d} faces {len(hulls):3d} hulls  gen {t_gen*1e3:7.1f} ms  coacd {t_coacd:6.2f} s"
              f"  load {t_load*1e3:6.1f} ms  pc {t_pc*1e3:6.1f} ms", flush=True)
    keys = ["generate_s", "coacd_s", "load_cached_s", "point_cloud_s", "load_plus_pc_s"]
    med = {k: statistics.median(r[k] for r in rows) for k in keys}
    print("\nmedian over", len(rows), "objects:")
    print(f"{'metric':16s} {'median':>10s}  target")
    targets = {"coacd_s": "<= 10 s", "load_plus_pc_s": "<= 0.05 s"}
    for k in keys:
        print(f"{k:16s} {med[k]:10.4f}  {targets.get(k, '')}")
    out = Path(__file__).parent / "results" / "objects.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"objects": rows, "median": med, "cpu_count": os.cpu_count()}, indent=2))
    print("wrote", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
