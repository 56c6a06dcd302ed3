"""Merge the finished shards of several dataset folders into one dataset.

    python -m dataset_tools.merge SRC [SRC ...] --out DST [--hands allegro shadow panda]

For datasets built in pieces (other machines, other budgets, a re-judged older build, one hand at a
time): every object whose shards are finished for all hands in some source is taken (the first source
that has it wins; an object no single source has for every hand is put together hand by hand; with
--most each object-hand pair comes from the source whose shard kept the most grasps), the shards are copied to DST/shards with their own stats (each keeps the parameters it
was built with), and DST is finalised like a build: conversations, bounds, stats, card, manifest.
The merge does not re-judge: merge only folders judged by the same test (`dataset_tools.rejudge`).
--hands: the hands DST holds (an object is taken when its shards of these hands are finished). DST is
new, empty or a dataset of these tools, and held locked (DST/.lock) for the merge; every shard taken
is checked (`build.check_shard`: its own rows, as many as its n_kept) before it is copied.
"""
from __future__ import annotations

import json
from pathlib import Path

from mg_env.cache import atomic_write_bytes, folder_lock, remove_stale_temp_files
from mg_env.cli import Parser, UsageError, int_at_least, make_folder, run
from mg_env.datasets import write_parquet

from .build import BUILD_FILE, _check_out, _unique, check_shard, finalize, shard_name, shard_path, shard_rows

HANDS = ("allegro", "shadow", "panda")


def finished_shards(src: Path) -> set[str]:
    """Names of the shards `src` has finished (their .json is written last)."""
    return {p.stem for p in (src / "shards").glob("*.json")}


def complete_objects(src: Path, hands, done: set[str] | None = None) -> list[str]:
    done = finished_shards(src) if done is None else done
    objects = {name.partition("__")[0] for name in done}
    return sorted(o for o in objects if all(shard_name(o, h) in done for h in hands))


def pick_shards(sources: list[Path], hands, most: bool = False) -> dict[str, dict[str, Path]]:
    """{object: {hand: source}}: an object finished for all hands in one source comes whole from the first
    such source; one finished in none of them alone is put together from several (each hand from the first
    source that has it: a dataset built hand by hand); an object some hand has in no source is left out.
    `most`: each (object, hand) from the source whose finished shard kept the most grasps (ties: the first),
    e.g. a second build of the pairs a first one left short."""
    if most:
        return _most_kept(sources, hands)
    out: dict[str, dict[str, Path]] = {}
    done = {src: finished_shards(src) for src in sources}
    for src in sources:
        for o in complete_objects(src, hands, done[src]):
            out.setdefault(o, {h: src for h in hands})
    for o in sorted({name.partition("__")[0] for names in done.values() for name in names} - set(out)):
        where = {h: next((src for src in sources if shard_name(o, h) in done[src]), None) for h in hands}
        if all(where.values()):
            out[o] = where
    return dict(sorted(out.items()))


def _most_kept(sources: list[Path], hands) -> dict[str, dict[str, Path]]:
    kept: dict[tuple[str, str], tuple[int, Path]] = {}
    for src in sources:
        for p in (src / "shards").glob("*.json"):
            o, _, h = p.stem.partition("__")
            if h not in hands:
                continue
            n = json.loads(p.read_text())["n_kept"]
            if (o, h) not in kept or n > kept[(o, h)][0]:
                kept[(o, h)] = (n, src)
    objects = sorted({o for o, _ in kept})
    return {o: {h: kept[(o, h)][1] for h in hands} for o in objects if all((o, h) in kept for h in hands)}


def merge(sources: list[str | Path], out: str | Path, hands=HANDS, seed: int = 0, most: bool = False) -> dict:
    from mg_env.cache import atomic_write_json

    out = Path(out)
    (out / "shards").mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(out / "shards")  # of a killed merge (the caller holds DST's lock)
    taken: dict[str, str | dict[str, str]] = {}
    picked = pick_shards(list(map(Path, sources)), hands, most)
    for o, where in picked.items():
        for h, src in where.items():  # the rows first (atomically), the .json last: it marks the shard finished
            raw = shard_path(src, o, h, ".json").read_bytes()
            rows = shard_rows(src, o, h)
            try:
                check_shard(o, h, json.loads(raw), rows)
            except ValueError as e:
                raise ValueError(f"merge: source {src}: {e}") from None
            write_parquet(shard_path(out, o, h, ".parquet"), rows)
            atomic_write_bytes(shard_path(out, o, h, ".json"), raw)
        sources_used = sorted({str(src) for src in where.values()})
        taken[o] = sources_used[0] if len(sources_used) == 1 else {h: str(src) for h, src in where.items()}
    if not taken:
        raise ValueError(f"merge: no object is finished for all hands {list(hands)} in the sources")
    objects = sorted(taken)
    request = {"hands": list(hands), "objects": objects, "seed": seed,
               "merged_from": sorted({str(src) for where in picked.values() for src in where.values()}),
               "object_sources": taken, **({"most": True} if most else {})}
    atomic_write_json(out / BUILD_FILE, request)
    return finalize(out, objects, list(hands), seed, request=request)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("sources", nargs="+",
                    help="dataset folders with finished shards (the first that has an object wins; "
                         "one that no source has for every hand is put together hand by hand)")
    ap.add_argument("--out", required=True, help="the merged dataset's folder: new, empty, or a dataset of this tool")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the conversations")
    ap.add_argument("--hands", nargs="+", default=list(HANDS), help="hands of the merged dataset")
    ap.add_argument("--most", action="store_true",
                    help="each (object, hand) from the source whose shard kept the most grasps (ties: the first)")
    a = ap.parse_args(argv)
    from mg_env.hands import HANDS as KNOWN

    hands = _unique(a.hands, "hands")
    bad = [h for h in hands if h not in KNOWN]  # one line now, not "no object is finished" later
    if bad:
        raise UsageError(f"--hands: unknown hand(s) {bad}; known: {', '.join(KNOWN)}")
    for src in a.sources:
        if not (Path(src) / "shards").is_dir():
            raise UsageError(f"sources: {src} is not a dataset folder (no shards/)")
    _check_out(Path(a.out))
    make_folder(a.out)
    with folder_lock(Path(a.out), "merge"):
        stats = merge(a.sources, a.out, hands=hands, seed=a.seed, most=a.most)
    print(json.dumps(stats["per_hand"], indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-merge`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
