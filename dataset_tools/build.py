"""Build a Multi-GraspSet-style dataset: synthesis -> physics filter -> annotation -> conversations.

    python -m dataset_tools.build --hands allegro shadow panda --objects 2 --grasps-per-object 4 \
        --out DIR [--workers W] [--ray] [--seed S] [--object-ids ID ... | --all-objects] [--max-shards N]

Dataset v1 (every library object x the three hands, resumable, shards committed as they finish):

    python -m dataset_tools.build --all-objects --grasps-per-object 8 --out datasets/multigraspset_v1 --workers 2

Work is split in (object, hand) shards (`run_shard`), each written atomically to
DIR/shards/; a rerun skips finished shards (resume). `--max-shards N` stops after N new shards (how
the tests simulate an interruption). When every shard is finished, the merged files are written
(grasps.parquet, conversations.jsonl, bounds.json, stats.json, README.md) and, last, manifest.json
(build parameters, counts, checksums: what `load_dataset` checks). Results are deterministic for a
seed: each shard has its own seed (hash of seed, object, hand), runs torch single-threaded and
builds a fresh physics scene.

A user can trust the folder: one build at a time holds DIR/.lock (fcntl; a second writer is
refused); DIR must be empty, new, or a dataset of this tool (its build.json); the build parameters
are stored in build.json and every shard's .json, and a rerun with other parameters (seed, grasps
per object, hands, objects, budgets) is refused unless --force, which rebuilds the shards that do
not match. A rerun removes the temp files a killed build left, and rebuilds every finished shard that
cannot be used (rows unreadable, not the shard's own, not numbering its n_kept, a grasp id twice; another
build's seed or parameters); the merge checks every shard again before it removes the old manifest.
User errors (bad numbers, unknown hand or object, --out a file) print one line.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from mg_env.cache import LOCK_FILE, folder_lock, remove_stale_temp_files
from mg_env.cli import Parser, UsageError, int_at_least, make_folder, run

from .card import empty_shard_reason
from mg_env.datasets import BUILD_FILE  # written first: the build parameters; marks the folder as ours

DEX_HANDS = ("allegro", "shadow")


class BuildError(UsageError):
    """A user error (arguments, the --out folder): the CLI prints it as one line."""


def shard_name(object_id: str, hand: str) -> str:
    return f"{object_id}__{hand}"


def shard_path(out: str | Path, object_id: str, hand: str, ext: str) -> Path:
    """DIR/shards/<object>__<hand><ext>: ".parquet" (the rows) or ".json" (the stats: the finished marker)."""
    return Path(out) / "shards" / (shard_name(object_id, hand) + ext)


def shard_rows(out: str | Path, object_id: str, hand: str) -> list[dict]:
    """The rows of a finished shard. A shipped dataset keeps one copy of its grasps: only the shards'
    .json (which pairs are finished, with their stats) beside grasps.parquet, whose rows of the pair
    stand in for the shard's .parquet; they must number the shard's n_kept."""
    from mg_env.datasets import read_rows

    path = shard_path(out, object_id, hand, ".parquet")
    if path.exists():
        return read_rows(path)
    merged = Path(out) / "grasps.parquet"
    if not merged.exists():
        raise FileNotFoundError(f"{path}: a finished shard without its rows, and no grasps.parquet to take them from")
    rows = [r for r in _merged_rows(str(merged), merged.stat().st_mtime_ns) if
            r["object_id"] == object_id and r["hand"] == hand]
    want = json.loads(shard_path(out, object_id, hand, ".json").read_text())["n_kept"]
    if len(rows) != want:
        raise ValueError(f"{shard_name(object_id, hand)}: grasps.parquet holds {len(rows)} of its rows, its .json "
                         f"says {want}: rebuild the shard (delete {path.with_suffix('.json').name})")
    return [dict(r) for r in rows]


def check_shard(object_id: str, hand: str, stats: dict, rows: list[dict]) -> None:
    """A shard's rows must be its own and agree with its .json: as many as n_kept, every row of this
    object and hand, no grasp id twice. Else ValueError naming the shard (a parquet copied over from
    another shard, an edited .json): such a shard would put duplicate or miscounted grasps in the card."""
    name = shard_name(object_id, hand)
    if stats.get("n_kept") != len(rows):
        raise ValueError(f"{name}: its .json says n_kept={stats.get('n_kept')} but its rows number {len(rows)}")
    foreign = sorted({f"{r['object_id']}__{r['hand']}" for r in rows} - {name})
    if foreign:
        raise ValueError(f"{name}: holds rows of another shard ({', '.join(foreign[:3])})")
    ids = [r["grasp_id"] for r in rows]
    if len(set(ids)) < len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"{name}: grasp id(s) {dup[:3]} appear more than once")


@functools.lru_cache(maxsize=2)
def _merged_rows(path: str, mtime_ns: int) -> tuple[dict, ...]:
    """grasps.parquet read once per version of the file (a finalize asks for every shard of it)."""
    from mg_env.datasets import read_rows

    return tuple(read_rows(Path(path)))


def shard_seed(seed: int, object_id: str, hand: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}:{object_id}:{hand}".encode()).digest()[:4], "big")


def default_params() -> dict:
    """Per-shard budgets. Panda: 10 K antipodal candidates (sampling is cheap: bench/synth.py measured
    1.5 s for 18 candidates; on large objects most fail in physics); at most 6 K physics tests per shard."""
    return {"batch": 64, "steps": 300, "max_rounds": 2, "panda_candidates_factor": 10, "max_tests_factor": 6}


def run_shard(object_id: str, hand: str, k: int, seed: int, out: str, params: dict | None = None) -> dict:
    """Synthesise, filter and annotate up to k grasps of `hand` on `object_id`; write the shard."""
    import torch

    from mg_env.objects import load_asset, split_of
    from mg_env.grasp import Grasp
    from .synth.annotate import annotate
    from mg_env.cache import atomic_write_json
    from mg_env.datasets import write_parquet
    from .synth.filter import PhysicsFilter

    p = {**default_params(), **(params or {})}
    done = shard_path(out, object_id, hand, ".json")
    if done.exists():
        return json.loads(done.read_text())
    torch.set_num_threads(1)
    rng = np.random.default_rng(shard_seed(seed, object_id, hand))
    t0 = time.perf_counter()
    asset = load_asset(object_id)
    filt = PhysicsFilter(hand, object_id, robust_k=int(p.get("robust", 0)))  # 0: the single trial
    from .synth.generate import generate

    # the generator and its hints come from the hand's HandSpec (synth/generate.py); CUDA when present
    gen = generate(asset, hand, k, rng, filt, p)
    kept, n_cand, t_gen, t_filter = gen.kept, gen.n_candidates, gen.t_generate, gen.t_filter  # CPU s
    filt.close()
    t = time.perf_counter()
    rows = [grasp_row(asset, hand, j, g, info, energy) for j, (g, info, energy) in enumerate(kept)]
    t_ann = time.perf_counter() - t
    if p.get("cross_check"):  # a second verdict per kept grasp (synth/cross_check.py)
        from .synth.cross_check import cross_check_rows

        cross_check_rows(rows, p["cross_check"])
    stats = {"object_id": object_id, "hand": hand, "k": k, "n_candidates": n_cand, "n_tested": filt.n_tested,
             "n_success": filt.n_success, "n_kept": len(rows), "seed": shard_seed(seed, object_id, hand),
             "acceptance": (len(rows) / filt.n_tested) if filt.n_tested else 0.0,
             "time": {"generate": t_gen, "filter": t_filter, "annotate": t_ann, "total": time.perf_counter() - t0},
             "params": p, "synthesis": gen.report}  # per part: candidates, tested, kept, why none
    write_parquet(shard_path(out, object_id, hand, ".parquet"), rows)
    atomic_write_json(done, stats)  # last: marks the shard finished
    return stats


def grasp_row(asset, hand: str, j: int, g, info: dict, energy: float | None) -> dict:
    """One dataset row for a kept grasp `g` of `hand` on `asset`, from the env's `info` of its test.
    The contact columns describe the hand as the simulation closed it (`info["closed_grasp"]`)."""
    from mg_env.grasp import Grasp
    from mg_env.objects import split_of
    from .synth.annotate import annotate
    from mg_env.datasets.conversations import canonical

    ann = annotate(g, asset, closed=Grasp.from_vector(hand, info["closed_grasp"]))
    oid = asset.object_id
    return {
        "grasp_id": f"{oid}:{hand}:{j:04d}", "hand": hand, "object_id": oid,
        "category": asset.category, "split": split_of(oid),
        "source": "dexopt" if hand in DEX_HANDS else "antipodal",
        "grasp": canonical(np.concatenate([g.position, g.rotation, g.joints])).tolist(),
        "closed_grasp": [float(x) for x in info["closed_grasp"]],  # the hand as physics closed it
        "energy": energy, "lift_height": info["lift_height"], "drift": info["drift"],
        "max_penetration": info["max_penetration"], "penetration_cm": ann["penetration_cm"], "q1": ann["q1"],
        "fingers_in_contact": list(info["fingers_in_contact"]), "contact_parts": ann["contact_parts"],
        "contact_fingers": ann["contact_fingers"], "contacts": ann["contacts"],
        "contact_text_detailed": ann["contact_text_detailed"], "contact_text_general": ann["contact_text_general"],
        "robustness": info.get("robustness"),  # with --robust K: the held fraction of the K perturbed trials
    }


def reannotate(out: str | Path) -> int:
    """Recompute the annotation columns (metrics, contacts, texts) of every finished shard in place.

    For when the metrics change after a build: the physics verdicts (which grasps were kept) stay,
    only what `annotate` derives from a grasp is redone. Returns the number of grasps re-annotated.
    """
    from mg_env.grasp import Grasp
    from mg_env.objects import load_asset
    from .synth.annotate import annotate
    from mg_env.datasets import write_parquet

    n = 0
    for done in sorted((Path(out) / "shards").glob("*.json")):
        s = json.loads(done.read_text())
        rows, path = shard_rows(out, s["object_id"], s["hand"]), done.with_suffix(".parquet")
        for r in rows:  # contacts of the hand as closed (shards built before that column: as stored)
            closed = Grasp.from_vector(r["hand"], r["closed_grasp"]) if r.get("closed_grasp") is not None else None
            r.update(annotate(Grasp.from_vector(r["hand"], r["grasp"]), load_asset(r["object_id"]), closed=closed))
        write_parquet(path, rows)
        n += len(rows)
    return n


def choose_objects(n: int, seed: int, build_order: bool = False) -> list[str]:
    """`n` library objects, spread evenly over all categories (round robin, seeded order in each).
    Sorted by id, or with `build_order` in the round-robin order itself: the order the shards are
    built in, so that an interrupted build of the whole library covers every category evenly."""
    from mg_env.objects import list_categories, list_objects

    rng = np.random.default_rng(seed)
    pools = [list(rng.permutation(list_objects(category=c))) for c in list_categories()]
    chosen: list[str] = []
    while len(chosen) < n and any(pools):
        for pool in pools:
            if pool and len(chosen) < n:
                chosen.append(str(pool.pop(0)))
    return chosen if build_order else sorted(chosen)


def finalize(out: Path, objects: list[str], hands: list[str], seed: int, rewrite=None,
             request: dict | None = None, recheck_per_hand: int = 20) -> dict:
    """Merge the finished shards into the dataset files; the manifest goes last (the finished marker).
    `recheck_per_hand` kept grasps per hand are re-simulated in fresh envs for the card (0: none)."""
    from mg_env.objects import load_asset
    from mg_env.datasets.conversations import make_conversations
    from mg_env.cache import atomic_write_bytes, atomic_write_json
    from mg_env.datasets import MANIFEST, grasp_bounds, object_geometry, write_manifest, write_parquet

    rows, shard_stats = [], []
    for o in objects:  # read and check everything first: a bad shard leaves the old dataset loadable
        for h in hands:
            stats_oh, rows_oh = json.loads(shard_path(out, o, h, ".json").read_text()), shard_rows(out, o, h)
            check_shard(o, h, stats_oh, rows_oh)
            rows += rows_oh
            shard_stats.append(stats_oh)
    ids = [r["grasp_id"] for r in rows]
    if len(set(ids)) < len(ids):  # check_shard holds each shard to its own ids; this is the whole dataset's
        raise ValueError(f"{out}: grasp id(s) {sorted({i for i in ids if ids.count(i) > 1})[:3]} appear in two shards")
    (out / MANIFEST).unlink(missing_ok=True)  # from here until the new one, the folder is unfinished
    parts = {o: list(load_asset(o).part_names) for o in objects}
    convs = make_conversations(rows, parts, seed=seed, rewrite=rewrite)
    write_parquet(out / "grasps.parquet", rows)
    atomic_write_bytes(out / "conversations.jsonl",
                       "".join(json.dumps(c, sort_keys=True) + "\n" for c in convs).encode())
    atomic_write_json(out / "bounds.json", grasp_bounds(rows))
    per_hand = {}
    for h in hands:
        ss = [s for s in shard_stats if s["hand"] == h]
        tested, kept = sum(s["n_tested"] for s in ss), sum(s["n_kept"] for s in ss)
        per_hand[h] = {"objects": len({s["object_id"] for s in ss if s["n_kept"]}), "grasps": kept,
                       "candidates": sum(s["n_candidates"] for s in ss), "tested": tested,
                       "physics_success": sum(s["n_success"] for s in ss),
                       "acceptance": kept / tested if tested else 0.0,
                       "conversations": sum(1 for c in convs if c["hands"][0] == h)}
    from .synth.cross_check import agreement

    from .card import card_stats, write_card
    from .recheck import recheck_grasps

    stats = {"seed": seed, "objects": objects, "hands": hands, "n_grasps": len(rows), "n_conversations": len(convs),
             "per_hand": per_hand, "cross_check": agreement(rows),
             "by_type": {t: sum(1 for c in convs if c["type"] == t) for t in ("single", "mix", "cross_hand")},
             "by_level": {l: sum(1 for c in convs if c["level"] == l) for l in ("low", "mid", "high")},
             "empty_shards": [{"shard": shard_name(s["object_id"], s["hand"]), "candidates": s["n_candidates"],
                               "tested": s["n_tested"], "why": empty_shard_reason(s)}
                              for s in shard_stats if s["n_kept"] == 0]}
    k = (request or {}).get("grasps_per_object") or max((s["k"] for s in shard_stats), default=0)
    stats.update(card_stats(rows, shard_stats, parts, k, hands))
    if recheck_per_hand:  # before the card and the manifest: the card reports it
        from mg_env.grasp import Grasp

        grasps = [(r["grasp_id"], r["object_id"], Grasp.from_vector(r["hand"], r["grasp"])) for r in rows]
        stats["recheck"] = recheck_grasps(grasps, recheck_per_hand, seed)
        atomic_write_json(out / "recheck.json", stats["recheck"])
    atomic_write_json(out / "stats.json", stats)
    write_card(out, stats)  # README.md and, for long lists, the CSVs beside it
    conv_source = "regenerable" if rewrite is None else "rewritten"  # may grasps + seed reproduce them?
    write_manifest(out, build={**(request or {"hands": hands, "objects": objects, "seed": seed}),
                               "conversations": conv_source},
                   counts={"grasps": len(rows), "conversations": len(convs), "shards": len(shard_stats)},
                   geometry=object_geometry(objects))
    return stats


def _load_hook(spec: str | None):
    if not spec:
        return None
    import importlib

    mod, _, fn = spec.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise BuildError(f"--llm-rewrite {spec!r}: {e} (give module:function)") from None


def _unique(items, what: str) -> list[str]:
    """Items in order without repeats (a repeat would give duplicate grasp ids); says what it dropped."""
    out = list(dict.fromkeys(items))
    if len(out) < len(items):
        dup = sorted({x for x in items if list(items).count(x) > 1})
        print(f"note: {what} {dup} given more than once; using each once", file=sys.stderr)
    return out


def check_request(hands: list[str], objects: list[str], k: int, seed: int) -> None:
    from mg_env.hands import HANDS
    from mg_env.objects import list_objects

    bad = [h for h in hands if h not in HANDS]
    if bad:
        raise BuildError(f"unknown hand(s) {bad}; known: {', '.join(HANDS)}")
    known = set(list_objects(source="all"))  # the real set too, when named
    bad = [o for o in objects if o not in known]
    if bad:
        raise BuildError(f"unknown object(s) {bad[:5]}{' ...' if len(bad) > 5 else ''}; see "
                         "mg_env.objects.list_objects() (imported meshes: set MG_ENV_LIBRARY)")
    if not hands or not objects:
        raise BuildError("nothing to build: no hands or no objects")
    if k < 1 or seed < 0:
        raise BuildError(f"grasps per object must be >= 1 and seed >= 0 (got {k}, {seed})")


def _check_out(out: Path) -> None:
    """Refuse an --out that is a file, or a non-empty folder that is not one of our datasets."""
    if out.exists() and not out.is_dir():
        raise BuildError(f"--out {out} is a file, not a folder")
    if not out.exists():
        return
    entries = {p.name for p in out.iterdir()} - {LOCK_FILE}
    legacy = (out / "shards").is_dir() and any((out / "shards").glob("*__*.json"))  # built before build.json
    if entries and BUILD_FILE not in entries and not legacy:
        raise BuildError(f"--out {out} is not empty and not a dataset of dataset_tools.build (no {BUILD_FILE}); "
                         "refusing to write into it: choose a new or empty folder")


def build_lock(out: Path):
    """Hold DIR/.lock for the whole build (mg_env.cache.folder_lock)."""
    make_folder(out)
    return folder_lock(out, "build")


def _mismatches(out: Path, request: dict) -> tuple[list[str], list[Path]]:
    """(differences from the stored build parameters, finished shards built with other parameters)."""
    diffs = []
    stored_path = out / BUILD_FILE
    if stored_path.exists():
        try:
            stored = json.loads(stored_path.read_text())
        except json.JSONDecodeError as e:
            stored = e
        if not isinstance(stored, dict):
            raise BuildError(f"--out {out}: {BUILD_FILE} is not a JSON object of build parameters "
                             f"({stored.msg if isinstance(stored, json.JSONDecodeError) else type(stored).__name__}); "
                             f"fix it, or delete it and rerun (the build writes it anew)")
        for key in ("hands", "objects", "grasps_per_object", "seed", "params"):
            if stored.get(key) != request[key]:
                diffs.append(f"{key}: dataset {stored.get(key)}, now {request[key]}")
    stale = []
    for o in request["objects"]:
        for h in request["hands"]:
            path = shard_path(out, o, h, ".json")
            if path.exists():
                s = json.loads(path.read_text())
                if (s["k"], s["seed"], s["params"]) != (request["grasps_per_object"], shard_seed(request["seed"], o, h),
                                                         request["params"]):
                    stale.append(path)
    if stale and not diffs:
        diffs.append(f"{len(stale)} finished shards were built with other parameters (e.g. {stale[0].stem})")
    return diffs, stale


def _unusable_shards(out: Path, request: dict) -> dict[str, str]:
    """{shard name: why} for finished shards the dataset must not be made from: rows that cannot be
    read or fail `check_shard` (miscounted, another shard's, duplicate ids), or parameters / seed of
    another build (a foreign shard)."""
    bad = {}
    for o in request["objects"]:
        for h in request["hands"]:
            name = shard_name(o, h)
            try:
                s = json.loads(shard_path(out, o, h, ".json").read_text())
                if (s["k"], s["seed"], s["params"]) != (request["grasps_per_object"], shard_seed(request["seed"], o, h),
                                                         request["params"]):
                    bad[name] = f"{name}: built with other parameters or seed"
                    continue
                check_shard(o, h, s, shard_rows(out, o, h))
            except Exception as e:  # a torn or flipped file: pyarrow / json raise many kinds
                bad[name] = f"{name}: {type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}"
    return bad


def _die_with_parent(parent: int) -> None:
    """Pool worker initializer: a worker must not outlive a killed build and keep writing shards into a
    folder another build now holds (Linux: the kernel sends SIGKILL when the parent dies; elsewhere a
    watcher thread exits when the parent is gone)."""
    import ctypes
    import signal
    import threading

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def build(hands, objects, k, out, seed=0, workers=1, use_ray=False, max_shards=None, params=None,
          progress=True, rewrite=None, reannotate_shards=False, force=False) -> dict | None:
    """Build (or resume) the dataset in `out`; returns its stats, or None while shards are missing."""
    from tqdm import tqdm

    from mg_env.cache import atomic_write_json

    hands, objects = _unique(hands, "hands"), _unique(objects, "object ids")
    check_request(hands, objects, k, seed)
    out = Path(out)
    _check_out(out)
    request = json.loads(json.dumps({"hands": hands, "objects": objects, "grasps_per_object": k, "seed": seed,
                                     "params": {**default_params(), **(params or {})}}))
    with build_lock(out):
        diffs, stale = _mismatches(out, request)
        if diffs and not force:
            raise BuildError(f"{out} was built with other parameters ({'; '.join(diffs)}); rerun with the "
                             "dataset's parameters, choose another --out, or pass --force to rebuild what differs")
        for path in stale:  # --force: the .json is the finished marker; without it the shard is redone
            path.unlink()
        (out / "shards").mkdir(parents=True, exist_ok=True)
        for folder in (out, out / "shards"):  # temp files of a killed build (we hold the lock: none is live)
            remove_stale_temp_files(folder)
        atomic_write_json(out / BUILD_FILE, request)
        if not _run(hands, objects, k, out, seed, workers, use_ray, max_shards, params, progress, tqdm):
            return None
        bad = _unusable_shards(out, request)
        if bad:  # corrupted, or written by a build that was killed while this one started: redo them
            print(f"rebuilding {len(bad)} unusable shard(s): {'; '.join(bad.values())}", file=sys.stderr)
            for name in bad:
                for ext in (".json", ".parquet"):
                    (out / "shards" / (name + ext)).unlink(missing_ok=True)
            if not _run(hands, objects, k, out, seed, workers, use_ray, None, params, progress, tqdm):
                return None
            still = _unusable_shards(out, request)
            if still:
                raise BuildError(f"shards still unusable after a rebuild: {'; '.join(still.values())}")
        if reannotate_shards:
            print(f"re-annotated {reannotate(out)} grasps", file=sys.stderr)
        return finalize(out, objects, hands, seed, rewrite=rewrite, request=request)


def _run(hands, objects, k, out, seed, workers, use_ray, max_shards, params, progress, tqdm) -> bool:
    """Run the missing shards (in this process, a process pool or Ray). True when all are finished."""
    jobs = [(o, h) for o in objects for h in hands]
    todo = [j for j in jobs if not shard_path(out, *j, ".json").exists()]
    if max_shards is not None:
        todo = todo[:max_shards]
    bar = tqdm(total=len(todo), desc="shards", disable=not progress)
    args = [(o, h, k, seed, str(out), params) for o, h in todo]

    def done(stats: dict) -> None:
        bar.update(1)
        if stats["n_kept"] == 0:
            tqdm.write(f"shard {shard_name(stats['object_id'], stats['hand'])}: no grasp: {empty_shard_reason(stats)}",
                       file=sys.stderr)

    if use_ray:
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(run_shard)
        pending = [remote.remote(*a) for a in args]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            done(ray.get(ready[0]))
    elif workers > 1:
        _run_pool(run_shard, args, workers, done, tqdm)
    else:
        for a in args:
            done(run_shard(*a))
    bar.close()
    missing = [j for j in jobs if not shard_path(out, *j, ".json").exists()]
    if missing:
        print(f"{len(missing)} of {len(jobs)} shards not finished; rerun the same command to resume", file=sys.stderr)
        return False
    return True


POOL_RESTARTS = 3  # a worker killed abruptly (v1: one segfault in libOpen3D in ~1,000 shards) restarts the pool


def _run_pool(fn, args: list[tuple], workers: int, done, tqdm) -> None:
    """`fn(*a)` (run_shard) for each shard in a process pool; when a worker dies, the unfinished shards
    go to a new pool (finished ones are on disk), at most POOL_RESTARTS times."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    for attempt in range(POOL_RESTARTS + 1):
        pending = [a for a in args if not shard_path(a[4], a[0], a[1], ".json").exists()]
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=_die_with_parent, initargs=(os.getpid(),)) as ex:
                for f in as_completed([ex.submit(fn, *a) for a in pending]):
                    done(f.result())
            return
        except BrokenProcessPool as e:
            if attempt == POOL_RESTARTS:
                raise
            tqdm.write(f"a worker died ({e}); restarting the pool for the unfinished shards", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"], help="hands to synthesise grasps for")
    ap.add_argument("--objects", type=int_at_least(1), default=2,
                    help="number of objects (chosen by seed) unless --object-ids")
    ap.add_argument("--object-ids", nargs="+", default=None, help="these library objects")
    ap.add_argument("--all-objects", action="store_true",
                    help="every library object, built category by category in turn (how v1 is built)")
    ap.add_argument("--grasps-per-object", type=int_at_least(1), default=4,
                    help="kept grasps wanted per (object, hand)")
    ap.add_argument("--out", required=True, help="dataset folder: new, empty, or a dataset of this tool (resumed)")
    ap.add_argument("--workers", type=int_at_least(1), default=1, help="processes (one shard each at a time)")
    ap.add_argument("--ray", action="store_true", help="run the shards as ray tasks instead")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="object choice and every shard's seed")
    ap.add_argument("--max-shards", type=int_at_least(0), default=None, help="stop after this many new shards")
    ap.add_argument("--batch", type=int_at_least(1), default=default_params()["batch"],
                    help="synthesis: candidates optimised together")
    ap.add_argument("--steps", type=int_at_least(1), default=default_params()["steps"],
                    help="synthesis: optimiser steps per batch")
    ap.add_argument("--panda-candidates-factor", type=int_at_least(1), default=default_params()["panda_candidates_factor"],
                    help="antipodal candidates per wanted Panda grasp")
    ap.add_argument("--max-tests-factor", type=int_at_least(1), default=default_params()["max_tests_factor"],
                    help="physics tests per wanted grasp, at most")
    ap.add_argument("--reannotate", action="store_true",
                    help="recompute metrics / contacts / texts of finished shards before writing the dataset")
    ap.add_argument("--llm-rewrite", default=None, help="module:function rewriting human turns (off by default)")
    ap.add_argument("--cross-check", choices=["mujoco"], default=None,
                    help="re-judge every kept grasp in this second engine and store its verdict (slower)")
    ap.add_argument("--robust", type=int_at_least(0), default=0,
                    help="keep a grasp only if it also holds in all K perturbed trials (mg_env.robust; 0: one trial)")
    ap.add_argument("--force", action="store_true",
                    help="rebuild the shards of an existing dataset that were built with other parameters")
    a = ap.parse_args(argv)
    if a.object_ids:
        objects = a.object_ids
    elif a.all_objects:
        from mg_env.objects import list_objects

        by_category = choose_objects(len(list_objects()), a.seed, build_order=True)
        objects = sorted(set(list_objects()) - set(by_category)) + by_category  # the primitives first
    else:
        objects = choose_objects(a.objects, a.seed)
        if len(objects) < a.objects:
            raise BuildError(f"--objects {a.objects}: the library has only {len(objects)} objects")
    stats = build(a.hands, objects, a.grasps_per_object, a.out, seed=a.seed, workers=a.workers, use_ray=a.ray,
                  max_shards=a.max_shards,
                  params={"batch": a.batch, "steps": a.steps, "panda_candidates_factor": a.panda_candidates_factor,
                          "max_tests_factor": a.max_tests_factor,
                          **({"cross_check": a.cross_check} if a.cross_check else {}),
                          **({"robust": a.robust} if a.robust else {})},
                  rewrite=_load_hook(a.llm_rewrite), reannotate_shards=a.reannotate, force=a.force)
    if stats:
        print(json.dumps(stats["per_hand"], indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-build`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
