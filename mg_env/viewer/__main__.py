"""python -m mg_env.viewer DATASET_OR_RESULTS [MORE ...] --out site/ [--per-group 4] [--limit 200] [--animate N]"""
from __future__ import annotations

import argparse

from . import build_site


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mg_env.viewer",
                                description="Write a static, offline HTML grasp viewer (open OUT/index.html).")
    p.add_argument("sources", nargs="+", help="dataset folders, results folders (records.jsonl) or .jsonl files")
    p.add_argument("--out", required=True, help="output folder (created; files in it are overwritten)")
    p.add_argument("--per-group", type=int, default=4, help="grasps shown per (source, object, hand)")
    p.add_argument("--limit", type=int, default=200, help="grasps shown in all")
    p.add_argument("--seed", type=int, default=0, help="which grasps are picked when there are more")
    p.add_argument("--animate", type=int, default=0,
                   help="re-simulate this many grasps (failures first) and show their trial as a GIF (~5 s each)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    index = build_site(a.sources, a.out, a.per_group, a.limit, a.seed, progress=not a.no_progress, animate=a.animate)
    print(f"wrote {index}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
