"""Start-up costs a user feels (run by hand): python bench/imports.py [--repeats 5]

  import_objects  - `import mg_env.objects` in a fresh interpreter (trimesh, numpy already imported)
  import_mg_env   - `import mg_env` in a fresh interpreter (registers every env id, builds no mesh)
  list_objects    - the first `list_objects()` (procedural ids from the category declarations)
  hull_cache      - CoACD hulls of a small imported L-shaped mesh: first computation vs a cache hit
Medians over the repeats; writes bench/results/imports.json. Targets: import_objects <= 0.5 s,
list_objects <= 0.05 s, a hull cache hit <= 0.2 s and <= 1/5 of the first computation.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mg_env.cli import int_at_least, run

OUT = Path(__file__).parent / "results" / "imports.json"
TIMED = {
    "import_objects": ("import trimesh, numpy, time; t = time.perf_counter(); import mg_env.objects; "
                       "print(time.perf_counter() - t)"),
    "import_mg_env": "import time; t = time.perf_counter(); import mg_env; print(time.perf_counter() - t)",
    "list_objects": ("import mg_env.objects as O, time; t = time.perf_counter(); O.list_objects(); "
                     "print(time.perf_counter() - t)"),
}
HULLS = r'''
import tempfile, time, trimesh
from pathlib import Path
import mg_env.objects as O
from dataset_tools.import_mesh import import_mesh
src = Path(tempfile.mkdtemp()) / "ell"; src.mkdir()
trimesh.creation.box((0.08, 0.02, 0.02), trimesh.transformations.translation_matrix((0.03, 0, 0.01))).export(src / "base.stl")
trimesh.creation.box((0.02, 0.02, 0.08), trimesh.transformations.translation_matrix((0, 0, 0.04))).export(src / "post.stl")
oid = import_mesh(src, category="bracket")
t = time.perf_counter(); O.load_asset(oid).collision_hulls; first = time.perf_counter() - t
O.load_asset.cache_clear()
t = time.perf_counter(); O.load_asset(oid).collision_hulls; hit = time.perf_counter() - t
print(first, hit)
'''


def timed(code: str, env: dict) -> list[float]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return [float(x) for x in out.stdout.split()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/imports.py", description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int_at_least(1), default=5, help="fresh interpreters per figure")
    a = ap.parse_args(argv)
    figures: dict[str, list[float]] = {k: [] for k in (*TIMED, "hull_first", "hull_cache_hit")}
    for _ in range(a.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "MG_ENV_CACHE": tmp, "MG_ENV_LIBRARY": str(Path(tmp) / "lib")}
            for name, code in TIMED.items():
                figures[name] += timed(code, env)
            first, hit = timed(HULLS, env)
            figures["hull_first"].append(first)
            figures["hull_cache_hit"].append(hit)
    median = {k: statistics.median(v) for k, v in figures.items()}
    for k, v in median.items():
        print(f"{k:16s} {v:8.4f} s")
    print(f"hull cache hit / first: {median['hull_cache_hit'] / median['hull_first']:.3f}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"median_s": median, "runs": figures, "repeats": a.repeats,
                               "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}, indent=1))
    print("wrote", OUT)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
