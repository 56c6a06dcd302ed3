"""Re-judge a dataset's grasps with the env's current default test; keep the survivors as a dataset.

    python -m dataset_tools.rejudge SRC --out DST [--objects ID ...] [--workers 2]

For when the judge changes (e.g. the honest "hold" test replacing the lenient "lift"): every grasp
of every finished shard of SRC goes through `env.step` again, in a fresh env per shard, and the
ones that still succeed are re-annotated from the hand as the simulation closed it and written to
DST as shards, then merged like a build (conversations, bounds, card, manifest). `DST/rejudge.json`
holds the survival per hand and the reasons for the failures. Resumable: finished DST shards
are skipped.
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from mg_env.cli import Parser, UsageError, int_at_least, make_folder, run

from .build import BUILD_FILE, _check_out, finalize, grasp_row, shard_name, shard_rows
from .merge import HANDS, complete_objects


def rejudge_shard(src: str, dst: str, object_id: str, hand: str) -> dict:
    """Re-test one shard's grasps; write the survivors as a DST shard; return its stats."""
    from mg_env.cache import atomic_write_json
    from mg_env.grasp import Grasp
    from mg_env.objects import load_asset
    from mg_env.protocols import failure_kind

    from mg_env.datasets import write_parquet
    from .synth.filter import PhysicsFilter

    name = shard_name(object_id, hand)
    out = Path(dst) / "shards" / name
    if out.with_suffix(".json").exists():
        return json.loads(out.with_suffix(".json").read_text())
    src_stats = json.loads((Path(src) / "shards" / f"{name}.json").read_text())
    rows = shard_rows(src, object_id, hand)
    asset = load_asset(object_id)
    filt = PhysicsFilter(hand, object_id)
    kept, failures = [], Counter()
    for r in rows:
        ok, g, info = filt.test(Grasp.from_vector(hand, r["grasp"]))
        if ok:
            kept.append(grasp_row(asset, hand, len(kept), g, info, r.get("energy")))
        else:
            failures[failure_kind(info["failure"])] += 1
    filt.close()
    stats = {**src_stats, "n_kept": len(kept), "n_success": len(kept),
             "acceptance": len(kept) / src_stats["n_tested"] if src_stats.get("n_tested") else 0.0,
             "rejudged": {"before": len(rows), "after": len(kept), "failures": dict(failures)}}
    write_parquet(out.with_suffix(".parquet"), kept)
    atomic_write_json(out.with_suffix(".json"), stats)  # last: marks the shard finished
    return stats


def shard_hands(src: Path) -> list[str]:
    """Hands with finished shards in `src`, the built-in ones first."""
    found = {p.stem.partition("__")[2] for p in (src / "shards").glob("*.json")}
    return [h for h in HANDS if h in found] + sorted(found - set(HANDS))


def rejudge(src: str | Path, dst: str | Path, objects: list[str] | None = None, workers: int = 1,
            progress: bool = True) -> dict:
    from tqdm import tqdm

    from mg_env.cache import atomic_write_json

    src, dst = Path(src), Path(dst)
    hands = shard_hands(src)
    complete = [o for o in complete_objects(src, hands) if objects is None or o in objects]
    if not complete:
        raise ValueError(f"rejudge: {src} has no object with finished shards for all of {hands}"
                         f"{' among ' + str(objects) if objects else ''}")
    pairs = [(o, h) for o in complete for h in hands]
    (dst / "shards").mkdir(parents=True, exist_ok=True)
    src_build = json.loads((src / BUILD_FILE).read_text()) if (src / BUILD_FILE).exists() else {}
    bar = tqdm(total=len(pairs), desc="rejudge", disable=not progress)
    stats = []
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            for f in as_completed([ex.submit(rejudge_shard, str(src), str(dst), o, h) for o, h in pairs]):
                stats.append(f.result())
                bar.update(1)
    else:
        for o, h in pairs:
            stats.append(rejudge_shard(str(src), str(dst), o, h))
            bar.update(1)
    bar.close()
    seed = int(src_build.get("seed", 0))
    request = {**src_build, "objects": complete, "hands": hands, "rejudged_from": str(src)}
    atomic_write_json(dst / BUILD_FILE, request)
    summary = {}
    for h in hands:
        ss = [s for s in stats if s["hand"] == h]
        before, after = sum(s["rejudged"]["before"] for s in ss), sum(s["rejudged"]["after"] for s in ss)
        fails = Counter()
        for s in ss:
            fails.update(s["rejudged"]["failures"])
        summary[h] = {"before": before, "after": after, "survival": after / before if before else 0.0,
                      "failures": dict(fails.most_common())}
    atomic_write_json(dst / "rejudge.json", {"source": str(src), "objects": complete, "per_hand": summary})
    finalize(dst, complete, hands, seed, request=request)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("src", help="a dataset folder with finished shards")
    ap.add_argument("--out", required=True, help="where the re-judged dataset is written")
    ap.add_argument("--objects", nargs="+", default=None, help="only these objects (default: every complete one)")
    ap.add_argument("--workers", type=int_at_least(1), default=1, help="processes (one shard each at a time)")
    a = ap.parse_args(argv)
    if not (Path(a.src) / "shards").is_dir():
        raise UsageError(f"src: {a.src} is not a dataset folder (no shards/)")
    if Path(a.out).resolve() == Path(a.src).resolve():  # it would read the shards it is rewriting
        raise UsageError(f"--out {a.out} is the source dataset; write the re-judged one to another folder")
    _check_out(Path(a.out))
    make_folder(a.out)
    print(json.dumps(rejudge(a.src, a.out, a.objects, a.workers), indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-rejudge`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
