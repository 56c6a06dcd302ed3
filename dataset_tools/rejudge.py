"""Re-judge a dataset's grasps with the env's current default test; keep the survivors as a dataset.

    python -m dataset_tools.rejudge SRC --out DST [--objects ID ...] [--workers 2] [--robust 8] [--cross-check mujoco]

For when the judge changes (e.g. the honest "hold" test replacing the lenient "lift", or labels
with a margin): every grasp of every finished shard of SRC goes through `env.step` again, in a
fresh env per shard; with `--robust K` (default `mg_env.physics.ROBUST_K`) a grasp survives only
if it also holds in all K perturbed trials (`dataset_tools.synth.filter`). Survivors are
re-annotated from the hand as the simulation closed it and written to DST as shards, then merged
like a build (conversations, bounds, card, manifest). With `--cross-check mujoco` (the default)
every grasp, kept or not, is judged by the same trial in MuJoCo too: kept rows carry the verdict
(`cross_check_success`), and each shard counts how often the two engines agree on the single
trial, both on the grasps PhysX accepts and on those it rejects after the penetration rule.
`DST/rejudge.json` holds the survival per hand, the reasons for the failures and the agreement.
Resumable: finished DST shards are skipped.
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from mg_env.cache import folder_lock
from mg_env.cli import Parser, UsageError, int_at_least, make_folder, run
from mg_env.physics import ROBUST_K

from .build import BUILD_FILE, _check_out, _die_with_parent, finalize, grasp_row, shard_name, shard_rows
from .card import folder_stats, refresh_manifest_card, write_card
from .merge import HANDS, complete_objects


# failures that the penetration rule or the clear start decide before any physics: engines are compared past them
BEFORE_PHYSICS = ("initial penetration", "approach blocked")


def engine_counts(pairs: list[tuple[bool, bool, str]]) -> dict:
    """(PhysX single-trial success, MuJoCo success, PhysX failure) per grasp -> the agreement counts."""
    past = [(p, m) for p, m, why in pairs if p or not why.startswith(BEFORE_PHYSICS)]
    return {"tested": len(pairs), "agree": sum(p == m for p, m, _ in pairs),
            "physx_held": sum(p for p, _, _ in pairs), "both_held": sum(p and m for p, m, _ in pairs),
            "past_penetration": len(past), "agree_past_penetration": sum(p == m for p, m in past),
            "physx_rejected_past_penetration": sum(not p for p, _ in past),
            "mujoco_held_physx_rejected": sum(m and not p for p, m in past)}


def agreement_shares(c: Counter | dict) -> dict:
    """The counts of `engine_counts` summed over shards, with the two agreement shares."""
    c = dict(c)
    c["agreement"] = c["agree"] / c["tested"] if c.get("tested") else 0.0
    c["agreement_past_penetration"] = (c["agree_past_penetration"] / c["past_penetration"]
                                       if c.get("past_penetration") else 0.0)
    return c


def rejudge_shard(src: str, dst: str, object_id: str, hand: str, robust_k: int = ROBUST_K,
                  cross_check: str | None = "mujoco") -> dict:
    """Re-test one shard's grasps; write the survivors as a DST shard; return its stats."""
    from mg_env.cache import atomic_write_json
    from mg_env.grasp import Grasp
    from mg_env.objects import load_asset
    from mg_env.protocols import failure_kind

    from mg_env.datasets import write_parquet
    from .synth.cross_check import CrossChecker
    from .synth.filter import PhysicsFilter

    name = shard_name(object_id, hand)
    out = Path(dst) / "shards" / name
    if out.with_suffix(".json").exists():
        return json.loads(out.with_suffix(".json").read_text())
    src_stats = json.loads((Path(src) / "shards" / f"{name}.json").read_text())
    rows = shard_rows(src, object_id, hand)
    asset = load_asset(object_id)
    filt = PhysicsFilter(hand, object_id, robust_k=robust_k)
    checker = CrossChecker(hand, object_id, cross_check) if cross_check else None
    kept, failures, engines = [], Counter(), []
    for r in rows:
        ok, g, info = filt.test(Grasp.from_vector(hand, r["grasp"]))
        cc = checker.verdict(g) if checker else {}
        if checker:  # the single trial of each engine: held before any perturbation
            single = ok or "robustness" in info
            engines.append((single, cc["cross_check_success"], "" if single else str(info["failure"])))
        if ok:
            kept.append({**grasp_row(asset, hand, len(kept), g, info, r.get("energy")), **cc})
        else:
            failures[failure_kind(info["failure"])] += 1
    filt.close()
    if checker:
        checker.close()
    stats = {**src_stats, "n_kept": len(kept), "n_success": len(kept),
             "acceptance": len(kept) / src_stats["n_tested"] if src_stats.get("n_tested") else 0.0,
             "rejudged": {"before": len(rows), "after": len(kept), "failures": dict(failures),
                          "robust_k": robust_k, **({"engines": engine_counts(engines)} if checker else {})}}
    write_parquet(out.with_suffix(".parquet"), kept)
    atomic_write_json(out.with_suffix(".json"), stats)  # last: marks the shard finished
    return stats


def shard_hands(src: Path) -> list[str]:
    """Hands with finished shards in `src`, the built-in ones first."""
    found = {p.stem.partition("__")[2] for p in (src / "shards").glob("*.json")}
    return [h for h in HANDS if h in found] + sorted(found - set(HANDS))


def rejudge(src: str | Path, dst: str | Path, objects: list[str] | None = None, workers: int = 1,
            progress: bool = True, robust_k: int = ROBUST_K, cross_check: str | None = "mujoco",
            hands: list[str] | None = None) -> dict:
    from tqdm import tqdm

    from mg_env.cache import atomic_write_json

    src, dst = Path(src), Path(dst)
    found = shard_hands(src)
    if hands is not None and set(hands) - set(found):
        raise ValueError(f"rejudge: hands {sorted(set(hands) - set(found))} have no shards in {src}; it has {found}")
    hands = found if hands is None else [h for h in found if h in hands]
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
        import os
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_die_with_parent, initargs=(os.getpid(),)) as ex:
            futures = [ex.submit(rejudge_shard, str(src), str(dst), o, h, robust_k, cross_check) for o, h in pairs]
            for f in as_completed(futures):
                stats.append(f.result())
                bar.update(1)
    else:
        for o, h in pairs:
            stats.append(rejudge_shard(str(src), str(dst), o, h, robust_k, cross_check))
            bar.update(1)
    bar.close()
    seed = int(src_build.get("seed", 0))
    request = {**src_build, "objects": complete, "hands": hands, "rejudged_from": str(src),
               "robust_k": robust_k, "cross_check": cross_check}
    atomic_write_json(dst / BUILD_FILE, request)
    summary = {}
    for h in hands:
        ss = [s for s in stats if s["hand"] == h]
        before, after = sum(s["rejudged"]["before"] for s in ss), sum(s["rejudged"]["after"] for s in ss)
        fails, engines = Counter(), Counter()
        for s in ss:
            fails.update(s["rejudged"]["failures"])
            engines.update(s["rejudged"].get("engines", {}))
        summary[h] = {"before": before, "after": after, "survival": after / before if before else 0.0,
                      "failures": dict(fails.most_common()), **({"engines": agreement_shares(engines)} if engines else {})}
    atomic_write_json(dst / "rejudge.json", {"source": str(src), "objects": complete, "robust_k": robust_k,
                                             "cross_check": cross_check, "per_hand": summary})
    finalize(dst, complete, hands, seed, request=request)
    write_card(dst, folder_stats(dst))  # with the re-judge's own section
    refresh_manifest_card(dst)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("src", help="a dataset folder with finished shards")
    ap.add_argument("--out", required=True, help="where the re-judged dataset is written")
    ap.add_argument("--objects", nargs="+", default=None, help="only these objects (default: every complete one)")
    ap.add_argument("--workers", type=int_at_least(1), default=1, help="processes (one shard each at a time)")
    ap.add_argument("--hands", nargs="+", default=None, help="only these hands (default: every hand with shards)")
    ap.add_argument("--robust", type=int_at_least(0), default=ROBUST_K,
                    help="K perturbed trials a grasp must all hold (0: the single trial only)")
    ap.add_argument("--cross-check", default="mujoco", choices=["mujoco", "none"],
                    help="judge every grasp in this engine too and count the agreement (none: skip)")
    a = ap.parse_args(argv)
    if not (Path(a.src) / "shards").is_dir():
        raise UsageError(f"src: {a.src} is not a dataset folder (no shards/)")
    if Path(a.out).resolve() == Path(a.src).resolve():  # it would read the shards it is rewriting
        raise UsageError(f"--out {a.out} is the source dataset; write the re-judged one to another folder")
    _check_out(Path(a.out))
    make_folder(a.out)
    with folder_lock(Path(a.out), "rejudge"):  # two rejudges into one folder would race on its shards
        summary = rejudge(a.src, a.out, a.objects, a.workers, robust_k=a.robust,
                          cross_check=None if a.cross_check == "none" else a.cross_check, hands=a.hands)
    print(json.dumps(summary, indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-rejudge`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
