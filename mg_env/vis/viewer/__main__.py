"""python -m mg_env.vis.viewer DATASET_OR_RESULTS [MORE ...] --out site/ [--per-group 4] [--limit 200] [--animate N]"""
from __future__ import annotations

from pathlib import Path

from mg_env.cli import Parser, UsageError, int_at_least, run

from . import build_site

PROG = "python -m mg_env.vis.viewer"


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog=PROG, description="Write a static, offline HTML grasp viewer (open OUT/index.html).")
    p.add_argument("sources", nargs="+", type=Path,
                   help="dataset folders, results folders (records.jsonl) or .jsonl files")
    p.add_argument("--out", required=True, type=Path, help="output folder (created; files in it are overwritten)")
    p.add_argument("--per-group", type=int_at_least(1), default=4, help="grasps shown per (source, object, hand)")
    p.add_argument("--limit", type=int_at_least(1), default=200, help="grasps shown in all")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="which grasps are picked when there are more")
    p.add_argument("--animate", type=int_at_least(0), default=0,
                   help="re-simulate this many grasps (failures first) and show their trial as a GIF (~5 s each)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.out.exists() and not a.out.is_dir():
        raise UsageError(f"--out {a.out} is a file; give a folder")
    index = build_site(a.sources, a.out, a.per_group, a.limit, a.seed, progress=not a.no_progress, animate=a.animate)
    print(f"wrote {index}")
    return 0


def cli() -> None:
    """The `mg-view` console script."""
    raise SystemExit(run(main, prog="mg-view"))


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
