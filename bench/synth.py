"""Synthesis throughput and quality, before / after in one run: accepted grasps per CPU-minute
per hand, on a fixed mix of library objects and the primitives, for each preset of
`dataset_tools.synth.generate` ("legacy": the parameters of the v0 build; "fast": the current
defaults). CPU time (time.process_time of the worker process: the machine is shared), all phases
of a shard included: loading the object, the physics scene, generating, the physics filter
(`env.step`, the default "hold" test: the judge), annotation. Imports are excluded.

    python bench/synth.py [--presets legacy fast] [--hands allegro shadow panda] [--k 4]
                          [--objects ...] [--workers 2] [--out bench/results/synth.json]
    python bench/synth.py --merge-from OTHER.json   # newer (preset, hand) runs of the same parameters

Quality per kept grasp: Q1 and Pen-d from the annotation (mg_env.metrics, as in the dataset) and
six-direction survival (the kept grasp re-tested in a fresh env with protocol "six_directions",
DexGraspNet's world-axis test; not timed). Per object: kept, tested, per-part counts and, for
pairs short of k, the measured reason (generate's report). One worker process per (preset, hand),
torch single-threaded: one process = one core.
"""
from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mg_env.cli import Parser, UsageError, int_at_least, run  # noqa: E402 - after the checkout is on the path

# 8 library objects of different categories (5-30 cm) and the 4 primitives
OBJECTS = ["mug_000", "hammer_000", "bottle_000", "bowl_000", "kettle_000", "screwdriver_000", "spray_bottle_000",
           "frying_pan_000", "cube_4cm", "cube_6cm", "cylinder_6x12cm", "sphere_6cm"]
SEED = 0


def run_hand(preset: str, hand: str, objects: list[str], k: int) -> dict:
    """One worker: every object for one (preset, hand); CPU seconds of this process."""
    import torch

    from mg_env.objects import load_asset
    from dataset_tools.synth.annotate import annotate
    from dataset_tools.synth.filter import PhysicsFilter
    from dataset_tools.synth.generate import generate

    torch.set_num_threads(1)
    per_object, kept_all = {}, []
    cpu0 = time.process_time()
    for i, obj in enumerate(objects):
        t = time.process_time()
        asset = load_asset(obj)
        filt = PhysicsFilter(hand, obj)
        gen = generate(asset, hand, k, np.random.default_rng([SEED, i]), filt, {"preset": preset})
        ann = [annotate(g, asset) for g, _, _ in gen.kept]
        filt.close()
        per_object[obj] = {"kept": len(gen.kept), "tested": gen.report["tested"], "candidates": gen.n_candidates,
                           "gated_penetration": gen.report.get("gated_penetration", 0),
                           "cpu_s": time.process_time() - t, "generate_cpu_s": gen.t_generate,
                           "filter_cpu_s": gen.t_filter,
                           "parts": {n: {key: r[key] for key in ("holdable", "candidates", "tested", "kept", "reason") if key in r}
                                     for n, r in gen.report["parts"].items()}}
        if "reason" in gen.report:
            per_object[obj]["reason"] = gen.report["reason"]
        kept_all += [(obj, g, a) for (g, _, _), a in zip(gen.kept, ann)]
    cpu = time.process_time() - cpu0
    # quality (not timed): Q1, Pen-d, survival of the six-direction test in a fresh env
    survive = []
    for obj in objects:
        mine = [g for o, g, _ in kept_all if o == obj]
        if mine:
            f6 = PhysicsFilter(hand, obj, protocol="six_directions")
            survive += [f6.test(g)[0] for g in mine]
            f6.close()
    q1 = [a["q1"] for _, _, a in kept_all if a["q1"] is not None]
    pen = [a["penetration_cm"] for _, _, a in kept_all]
    n_kept = len(kept_all)
    multi = {o: r for o, r in per_object.items() if sum(p["holdable"] for p in r["parts"].values()) >= 2}
    parts_holdable = sum(p["holdable"] for r in multi.values() for p in r["parts"].values())
    parts_covered = sum(p["holdable"] and p["kept"] > 0 for r in multi.values() for p in r["parts"].values())
    return {"preset": preset, "hand": hand, "accepted": n_kept, "requested": k * len(objects),
            "tested": sum(r["tested"] for r in per_object.values()),
            "candidates": sum(r["candidates"] for r in per_object.values()), "cpu_s": cpu,
            "gated_penetration": sum(r["gated_penetration"] for r in per_object.values()),
            # acceptance: kept / physics tests (candidates past the env's initial-penetration rule are not tested)
            "acceptance": n_kept / max(1, sum(r["tested"] for r in per_object.values())),
            "accepted_per_cpu_min": n_kept / cpu * 60,
            "cpu_split_s": {"generate": sum(r["generate_cpu_s"] for r in per_object.values()),
                            "filter": sum(r["filter_cpu_s"] for r in per_object.values())},
            "pairs_short_of_k": sorted(o for o, r in per_object.items() if r["kept"] < k),
            "multi_part_coverage": {"objects": len(multi), "holdable_parts": parts_holdable, "covered": parts_covered},
            "quality": {"median_q1": float(np.median(q1)) if q1 else None, "q1_positive": float(np.mean(np.array(q1) > 0)) if q1 else None,
                        "median_pen_cm": float(np.median(pen)) if pen else None,
                        "six_direction_survival": float(np.mean(survive)) if survive else None},
            "per_object": per_object}


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--presets", nargs="+", default=["legacy", "fast"], choices=["legacy", "fast"],
                    help="presets timed")
    ap.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"], help="hands timed")
    ap.add_argument("--objects", nargs="+", default=OBJECTS, help="objects synthesised on")
    ap.add_argument("--k", type=int_at_least(1), default=4, help="grasps requested per (object, hand)")
    ap.add_argument("--workers", type=int_at_least(1), default=2, help="processes (one core each)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "synth.json"),
                    help="figures file (JSON)")
    ap.add_argument("--merge-from", nargs="+", default=[], help="merge the runs of these result files into --out (no runs)")
    a = ap.parse_args(argv)
    import torch

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    res = {"command": "python bench/synth.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
                       "cuda": torch.cuda.is_available(), "cores_per_worker": 1, "commit": commit},
           "params": {"k": a.k, "objects": a.objects, "seed": SEED}, "runs": {}}
    if a.merge_from:  # no runs: newer (preset, hand) runs from other result files replace those in --out
        res = json.loads(Path(a.out).read_text())
        for f in a.merge_from:
            new = json.loads(Path(f).read_text())
            if new["params"] != res["params"]:
                raise UsageError(f"--merge-from: {f} was run with other parameters {new['params']}")
            res["runs"].update(new["runs"])
            res.setdefault("merged", []).append({"command": new["command"], "runs": sorted(new["runs"])})
        _finish(res, a.out)
        return 0
    jobs = [(p, h) for h in a.hands for p in a.presets]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=get_context("spawn")) as ex:
        futs = {ex.submit(run_hand, p, h, a.objects, a.k): (p, h) for p, h in jobs}
        for f in as_completed(futs):
            r = f.result()
            r["command"], r["commit"] = res["command"], commit
            res["runs"][f"{r['preset']}/{r['hand']}"] = r
            print(f"{r['preset']:>6} {r['hand']:>7}: {r['accepted']}/{r['requested']} accepted, "
                  f"{r['accepted_per_cpu_min']:.1f} per CPU-min, acceptance {r['acceptance']:.2f}, quality {json.dumps(r['quality'])}", flush=True)
    res["wall_s"] = time.perf_counter() - t0
    _finish(res, a.out)
    return 0


def _finish(res: dict, out: str) -> None:
    res["speedup"] = {}
    for h in sorted({r["hand"] for r in res["runs"].values()}):
        if f"legacy/{h}" in res["runs"] and f"fast/{h}" in res["runs"]:
            b, f = res["runs"][f"legacy/{h}"], res["runs"][f"fast/{h}"]
            res["speedup"][h] = f["accepted_per_cpu_min"] / max(b["accepted_per_cpu_min"], 1e-9)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(res, indent=1) + "\n")
    print("speedup (fast / legacy accepted per CPU-min):", json.dumps(res["speedup"]))


if __name__ == "__main__":
    raise SystemExit(run(main))
