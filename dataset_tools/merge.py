"""Merge the finished shards of several dataset folders into one dataset.

    python -m dataset_tools.merge SRC [SRC ...] --out DST

For datasets built in pieces (other machines, other budgets, a re-judged older build): every
object whose shards are finished for all hands in some source is taken (the first source that has
it wins), the shards are copied to DST/shards with their own stats (each keeps the parameters it
was built with), and DST is finalised like a build: conversations, bounds, stats, card, manifest.
The merge does not re-judge: merge only folders judged by the same test (`dataset_tools.rejudge`).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from mg_env.cli import Parser, UsageError, int_at_least, make_folder, run
from mg_env.datasets import write_parquet

from .build import BUILD_FILE, _check_out, finalize, shard_name, shard_path, shard_rows

HANDS = ("allegro", "shadow", "panda")


def complete_objects(src: Path, hands) -> list[str]:
    done = {p.stem for p in (src / "shards").glob("*.json")}
    objects = {name.partition("__")[0] for name in done}
    return sorted(o for o in objects if all(shard_name(o, h) in done for h in hands))


def merge(sources: list[str | Path], out: str | Path, hands=HANDS, seed: int = 0) -> dict:
    from mg_env.cache import atomic_write_json

    out = Path(out)
    (out / "shards").mkdir(parents=True, exist_ok=True)
    taken: dict[str, str] = {}
    for src in map(Path, sources):
        for o in complete_objects(src, hands):
            if o in taken:
                continue
            for h in hands:  # the rows first (atomically), the .json last: it marks the shard finished
                write_parquet(shard_path(out, o, h, ".parquet"), shard_rows(src, o, h))
                name = shard_name(o, h) + ".json"
                shutil.copyfile(src / "shards" / name, out / "shards" / (name + ".tmp"))
                (out / "shards" / (name + ".tmp")).replace(out / "shards" / name)
            taken[o] = str(src)
    if not taken:
        raise ValueError(f"merge: no object is finished for all hands {list(hands)} in the sources")
    objects = sorted(taken)
    request = {"hands": list(hands), "objects": objects, "seed": seed, "merged_from": sorted(set(taken.values())),
               "object_sources": taken}
    atomic_write_json(out / BUILD_FILE, request)
    return finalize(out, objects, list(hands), seed, request=request)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("sources", nargs="+",
                    help="dataset folders with finished shards (the first that has an object wins)")
    ap.add_argument("--out", required=True, help="the merged dataset's folder: new, empty, or a dataset of this tool")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the conversations")
    a = ap.parse_args(argv)
    for src in a.sources:
        if not (Path(src) / "shards").is_dir():
            raise UsageError(f"sources: {src} is not a dataset folder (no shards/)")
    _check_out(Path(a.out))
    make_folder(a.out)
    stats = merge(a.sources, a.out, seed=a.seed)
    print(json.dumps(stats["per_hand"], indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-merge`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
