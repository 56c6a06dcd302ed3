"""Build a Multi-GraspSet-style dataset: synthesis -> physics filter -> annotation -> conversations.

    python -m dataset_tools.build --hands allegro shadow panda --objects 2 --grasps-per-object 4 \
        --out DIR [--workers W] [--ray] [--seed S] [--object-ids ID ...] [--max-shards N]

Work is split in (object, hand) shards (`run_shard`), each written atomically to
DIR/shards/; a rerun skips finished shards (resume). `--max-shards N` stops after N new shards (how
the tests simulate an interruption). When every shard is finished, the merged files are written
(grasps.parquet, conversations.jsonl, bounds.json, stats.json, README.md). Results are
deterministic for a seed: each shard has its own seed (hash of seed, object, hand), runs torch
single-threaded and builds a fresh physics scene.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

DEX_HANDS = ("allegro", "shadow")


def shard_name(object_id: str, hand: str) -> str:
    return f"{object_id}__{hand}"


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
    from dataset_tools.synth.annotate import annotate
    from mg_env.cache import atomic_write_json
    from dataset_tools.synth.dataset import write_parquet
    from dataset_tools.synth.filter import PhysicsFilter

    p = {**default_params(), **(params or {})}
    base = Path(out) / "shards" / shard_name(object_id, hand)
    if base.with_suffix(".json").exists():
        return json.loads(base.with_suffix(".json").read_text())
    torch.set_num_threads(1)
    rng = np.random.default_rng(shard_seed(seed, object_id, hand))
    t0 = time.perf_counter()
    asset = load_asset(object_id)
    filt = PhysicsFilter(hand, object_id)
    kept: list[tuple] = []  # (grasp, info, energy)
    t_gen = t_filter = 0.0
    n_cand = 0
    max_tests = p["max_tests_factor"] * k
    if hand in DEX_HANDS:
        from dataset_tools.synth.optimizer import DexOptimizer, OptimConfig
        from mg_env.grasp import Grasp

        # CUDA when present (`device=None`), else CPU; results are deterministic per device.
        opt = DexOptimizer(hand, OptimConfig(batch=p["batch"], steps=p["steps"]), device=p.get("device"))
        for _ in range(p["max_rounds"]):
            if len(kept) >= k or filt.n_tested >= max_tests:
                break
            t = time.perf_counter()
            res = opt.run(asset, seed=int(rng.integers(2**31)))
            t_gen += time.perf_counter() - t
            n_cand += len(res["grasps"])
            order = [i for i in np.argsort(res["energy"]["total"], kind="stable") if res["selected"][i]]
            t = time.perf_counter()
            for i in order:
                if len(kept) >= k or filt.n_tested >= max_tests:
                    break
                ok, g, info = filt.test(Grasp.from_vector(hand, res["grasps"][i]))
                if ok:
                    kept.append((g, info, float(res["energy"]["total"][i])))
            t_filter += time.perf_counter() - t
    else:
        from dataset_tools.synth.gripper import AntipodalSampler

        t = time.perf_counter()
        cands = AntipodalSampler(filt.env.physics).sample(asset, p["panda_candidates_factor"] * k, rng)
        t_gen += time.perf_counter() - t
        n_cand = len(cands)
        t = time.perf_counter()
        for g in cands:
            if len(kept) >= k or filt.n_tested >= max_tests:
                break
            ok, g2, info = filt.test(g)
            if ok:
                kept.append((g2, info, None))
        t_filter += time.perf_counter() - t
    filt.close()
    t = time.perf_counter()
    from dataset_tools.synth.conversations import canonical

    rows = []
    for j, (g, info, energy) in enumerate(kept):
        ann = annotate(g, asset)
        rows.append({
            "grasp_id": f"{object_id}:{hand}:{j:04d}", "hand": hand, "object_id": object_id,
            "category": asset.category, "split": split_of(object_id),
            "source": "dexopt" if hand in DEX_HANDS else "antipodal",
            "grasp": canonical(np.concatenate([g.position, g.rotation, g.joints])).tolist(),
            "energy": energy, "lift_height": info["lift_height"], "drift": info["drift"],
            "max_penetration": info["max_penetration"], "penetration_cm": ann["penetration_cm"], "q1": ann["q1"],
            "fingers_in_contact": list(info["fingers_in_contact"]), "contact_parts": ann["contact_parts"],
            "contact_fingers": ann["contact_fingers"], "contacts": ann["contacts"],
            "contact_text_detailed": ann["contact_text_detailed"], "contact_text_general": ann["contact_text_general"],
        })
    t_ann = time.perf_counter() - t
    stats = {"object_id": object_id, "hand": hand, "k": k, "n_candidates": n_cand, "n_tested": filt.n_tested,
             "n_success": filt.n_success, "n_kept": len(rows), "seed": shard_seed(seed, object_id, hand),
             "acceptance": (len(rows) / filt.n_tested) if filt.n_tested else 0.0,
             "time": {"generate": t_gen, "filter": t_filter, "annotate": t_ann, "total": time.perf_counter() - t0},
             "params": p}
    write_parquet(base.with_suffix(".parquet"), rows)
    atomic_write_json(base.with_suffix(".json"), stats)  # last: marks the shard finished
    return stats


def reannotate(out: str | Path) -> int:
    """Recompute the annotation columns (metrics, contacts, texts) of every finished shard in place.

    For when the metrics change after a build: the physics verdicts (which grasps were kept) stay,
    only what `annotate` derives from a grasp is redone. Returns the number of grasps re-annotated.
    """
    from mg_env.grasp import Grasp
    from mg_env.objects import load_asset
    from dataset_tools.synth.annotate import annotate
    from dataset_tools.synth.dataset import read_rows, write_parquet

    n = 0
    for path in sorted((Path(out) / "shards").glob("*.parquet")):
        rows = read_rows(path)
        for r in rows:
            r.update(annotate(Grasp.from_vector(r["hand"], r["grasp"]), load_asset(r["object_id"])))
        write_parquet(path, rows)
        n += len(rows)
    return n


def choose_objects(n: int, seed: int) -> list[str]:
    """`n` library objects, spread evenly over all categories (round robin, seeded order in each)."""
    from mg_env.objects import list_categories, list_objects

    rng = np.random.default_rng(seed)
    pools = [list(rng.permutation(list_objects(category=c))) for c in list_categories()]
    chosen: list[str] = []
    while len(chosen) < n and any(pools):
        for pool in pools:
            if pool and len(chosen) < n:
                chosen.append(str(pool.pop(0)))
    return sorted(chosen)


def finalize(out: Path, objects: list[str], hands: list[str], seed: int, rewrite=None) -> dict:
    from mg_env.objects import load_asset
    from dataset_tools.synth.conversations import make_conversations
    from mg_env.cache import atomic_write_bytes, atomic_write_json
    from dataset_tools.synth.dataset import grasp_bounds, read_rows, write_parquet

    rows, shard_stats = [], []
    for o in objects:
        for h in hands:
            base = out / "shards" / shard_name(o, h)
            rows += read_rows(base.with_suffix(".parquet"))
            shard_stats.append(json.loads(base.with_suffix(".json").read_text()))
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
    stats = {"seed": seed, "objects": objects, "hands": hands, "n_grasps": len(rows), "n_conversations": len(convs),
             "per_hand": per_hand,
             "by_type": {t: sum(1 for c in convs if c["type"] == t) for t in ("single", "mix", "cross_hand")},
             "by_level": {l: sum(1 for c in convs if c["level"] == l) for l in ("low", "mid", "high")}}
    atomic_write_json(out / "stats.json", stats)
    atomic_write_bytes(out / "README.md", dataset_card(stats).encode())
    return stats


def dataset_card(s: dict) -> str:
    lines = ["# Grasp dataset (mg_env, Multi-GraspSet style)", "",
             "Built by `python -m dataset_tools.build` (see docs/dataset.md). Files: `grasps.parquet` (one row per "
             "kept grasp), `conversations.jsonl` (LLaVA-style, rows referenced by `grasp_ids`), `bounds.json` "
             "(per-hand per-dimension bounds over the train split), `stats.json`, `shards/`.", "",
             f"Seed {s['seed']}; {len(s['objects'])} objects: {', '.join(s['objects'])}.", "",
             "| Hand | Objects | Grasps | Conversations | Tested | Physics success | Acceptance |",
             "|---|---|---|---|---|---|---|"]
    for h, d in s["per_hand"].items():
        lines.append(f"| {h} | {d['objects']} | {d['grasps']} | {d['conversations']} | {d['tested']} | "
                     f"{d['physics_success']} | {d['acceptance']:.2f} |")
    tot = s["per_hand"].values()
    lines.append(f"| total | {len(s['objects'])} | {s['n_grasps']} | {s['n_conversations']} | "
                 f"{sum(d['tested'] for d in tot)} | {sum(d['physics_success'] for d in tot)} | - |")
    lines += ["", "Acceptance = kept / physically tested candidates (kept: env success and initial penetration "
              "<= 3 mm).", "", f"Conversation types: {s['by_type']}; levels: {s['by_level']}.", ""]
    return "\n".join(lines)


def _load_hook(spec: str | None):
    if not spec:
        return None
    import importlib

    mod, _, fn = spec.partition(":")
    return getattr(importlib.import_module(mod), fn)


def build(hands, objects, k, out, seed=0, workers=1, use_ray=False, max_shards=None, params=None,
          progress=True, rewrite=None, reannotate_shards=False) -> dict | None:
    from tqdm import tqdm

    out = Path(out)
    (out / "shards").mkdir(parents=True, exist_ok=True)
    jobs = [(o, h) for o in objects for h in hands]
    todo = [j for j in jobs if not (out / "shards" / (shard_name(*j) + ".json")).exists()]
    if max_shards is not None:
        todo = todo[:max_shards]
    bar = tqdm(total=len(todo), desc="shards", disable=not progress)
    args = [(o, h, k, seed, str(out), params) for o, h in todo]
    if use_ray:
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(run_shard)
        pending = [remote.remote(*a) for a in args]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ray.get(done)
            bar.update(len(done))
    elif workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            for f in as_completed([ex.submit(run_shard, *a) for a in args]):
                f.result()
                bar.update(1)
    else:
        for a in args:
            run_shard(*a)
            bar.update(1)
    bar.close()
    missing = [j for j in jobs if not (out / "shards" / (shard_name(*j) + ".json")).exists()]
    if missing:
        print(f"{len(missing)} of {len(jobs)} shards not finished; rerun the same command to resume", file=sys.stderr)
        return None
    if reannotate_shards:
        print(f"re-annotated {reannotate(out)} grasps", file=sys.stderr)
    return finalize(out, objects, hands, seed, rewrite=rewrite)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dataset_tools.build", description=__doc__.split("\n")[0])
    ap.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"])
    ap.add_argument("--objects", type=int, default=2, help="number of objects (chosen by seed) unless --object-ids")
    ap.add_argument("--object-ids", nargs="+", default=None)
    ap.add_argument("--grasps-per-object", type=int, default=4)
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--ray", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-shards", type=int, default=None, help="stop after this many new shards")
    ap.add_argument("--batch", type=int, default=default_params()["batch"])
    ap.add_argument("--steps", type=int, default=default_params()["steps"])
    ap.add_argument("--panda-candidates-factor", type=int, default=default_params()["panda_candidates_factor"],
                    help="antipodal candidates per wanted Panda grasp")
    ap.add_argument("--max-tests-factor", type=int, default=default_params()["max_tests_factor"],
                    help="physics tests per wanted grasp, at most")
    ap.add_argument("--reannotate", action="store_true",
                    help="recompute metrics / contacts / texts of finished shards before writing the dataset")
    ap.add_argument("--llm-rewrite", default=None, help="module:function rewriting human turns (off by default)")
    a = ap.parse_args(argv)
    objects = a.object_ids or choose_objects(a.objects, a.seed)
    stats = build(a.hands, objects, a.grasps_per_object, a.out, seed=a.seed, workers=a.workers, use_ray=a.ray,
                  max_shards=a.max_shards,
                  params={"batch": a.batch, "steps": a.steps, "panda_candidates_factor": a.panda_candidates_factor,
                          "max_tests_factor": a.max_tests_factor},
                  rewrite=_load_hook(a.llm_rewrite), reannotate_shards=a.reannotate)
    if stats:
        print(json.dumps(stats["per_hand"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
