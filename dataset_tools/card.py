"""The dataset card: what a finished build holds, how it was made and how good it is, in README.md.

Every number comes from the shards' stats and the merged rows (`card_stats`), so the card of a
dataset can be regenerated from its folder. Sections: Table-1 counts next to the paper's, per-hand
acceptance, quality distribution per hand, build time, the re-check in fresh envs, pairs short of
the requested grasps with the measured reason, and per-part counts for objects with several parts.
"""
from __future__ import annotations

from collections import Counter

import numpy as np

# Multi-GraspLLM, Table 1: Multi-GraspSet (3 hands, 2.1k objects, 120k grasps, 1M conversations)
PAPER = {"hands": 3, "objects": 2100, "grasps": 120_000, "conversations": 1_000_000}
GENERATOR_WORDS = {"dexopt": "optimiser", "antipodal": "antipodal sampler"}  # synth/generate.py's names
QUANTILES = (0.1, 0.5, 0.9)  # the quality distribution: 10th percentile, median, 90th percentile


def empty_shard_reason(s: dict) -> str:
    """Why a shard kept no grasp, in words (for the log and the dataset card)."""
    if s["n_candidates"] == 0:
        gen = (s.get("synthesis") or {}).get("generator")
        why = f"the {GENERATOR_WORDS.get(gen, 'generator')} produced no candidates"
        try:
            from mg_env.hands import get_hand
            from mg_env.objects import load_asset

            spec = get_hand(s["hand"])
            hull = load_asset(s["object_id"]).mesh.convex_hull  # thinnest width: along one of its face normals
            proj = hull.face_normals @ hull.vertices.T
            thin = float((proj.max(1) - proj.min(1)).min())
            if spec.n_joints == 1 and thin > float(spec.joint_limits[0, 1]):
                why += (f": the object is {100 * thin:.1f} cm at its thinnest, the {s['hand']} opens "
                        f"{100 * float(spec.joint_limits[0, 1]):.1f} cm")
        except Exception:  # noqa: BLE001 - the reason is a courtesy; the counts above are the facts
            pass
        return why
    if s["n_tested"] == 0:
        return f"none of the {s['n_candidates']} candidates was selected for a physics test"
    return f"no grasp kept from {s['n_tested']} physics tests ({s['n_success']} physics successes)"


def short_reason(s: dict) -> str:
    """Why a shard kept fewer grasps than asked: the tests it ran and what made them fail, most common first."""
    failures = (s.get("synthesis") or {}).get("failures") or {}
    top = ", ".join(f"{why} ({n})" for why, n in Counter(failures).most_common(3))
    base = empty_shard_reason(s) if s["n_kept"] == 0 else \
        f"{s['n_kept']} held in {s['n_tested']} physics tests of {s['n_candidates']} candidates"
    return base + (f"; most common failures: {top}" if top else "")


def quality(rows: list[dict], hands: list[str]) -> dict:
    """Per hand: 10th/50th/90th percentiles of the kept grasps' Q1, penetration (cm), drift (m) and
    fingers in contact."""
    out = {}
    for h in hands:
        rs = [r for r in rows if r["hand"] == h]
        cols = {"q1": [r["q1"] for r in rs], "penetration_cm": [r["penetration_cm"] for r in rs],
                "drift": [r["drift"] for r in rs], "fingers": [len(r["fingers_in_contact"]) for r in rs]}
        out[h] = {k: [float(np.quantile(np.asarray(v, float), q)) for q in QUANTILES] if v else None
                  for k, v in cols.items()}
    return out


def build_time(shard_stats: list[dict], hands: list[str]) -> dict:
    """Core-seconds per hand: the phases (generate, filter, annotate) and each shard's wall total."""
    out = {}
    for h in hands:
        ss = [s for s in shard_stats if s["hand"] == h]
        phases = {p: sum(s["time"][p] for s in ss) for p in ("generate", "filter", "annotate")}
        totals = sorted(s["time"]["total"] for s in ss)
        out[h] = {**phases, "phases": sum(phases.values()), "total": sum(totals),
                  "median_shard": float(np.median(totals)) if totals else 0.0, "max_shard": totals[-1] if totals else 0.0}
    return out


def part_counts(rows: list[dict], shard_stats: list[dict], parts: dict[str, list[str]]) -> dict:
    """Objects with two or more parts: per part and hand, the kept grasps touching it, and, for a part
    with none, why (the generator's per-part report, where the shard stored one)."""
    out = {}
    touched_by = {}  # (object, hand) -> Counter of the parts its kept grasps touch
    for r in rows:
        touched_by.setdefault((r["object_id"], r["hand"]), Counter()).update(set(r["contact_parts"]))
    by_shard = {(s["object_id"], s["hand"]): s for s in shard_stats}
    for (o, h), s in sorted(by_shard.items()):
        if len(parts.get(o, ())) < 2:
            continue
        touched = touched_by.get((o, h), Counter())
        report = (s.get("synthesis") or {}).get("parts") or {}
        cell = out.setdefault(o, {}).setdefault(h, {})
        for p in parts[o]:
            cell[p] = {"kept": touched.get(p, 0)}
            if not touched.get(p) and p in report:
                r = report[p]
                cell[p]["why"] = r.get("reason") or ("not holdable by this hand" if not r.get("holdable", True)
                                                     else f"none of {r.get('tested', 0)} tested held")
    return out


def card_stats(rows: list[dict], shard_stats: list[dict], parts: dict[str, list[str]], k: int, hands: list[str]) -> dict:
    """The card's measured sections (merged into the build's stats.json)."""
    short = [{"shard": f"{s['object_id']}__{s['hand']}", "kept": s["n_kept"], "candidates": s["n_candidates"],
              "tested": s["n_tested"], "why": short_reason(s)} for s in shard_stats if s["n_kept"] < k]
    return {"k": k, "categories": sorted({r["category"] for r in rows}), "quality": quality(rows, hands),
            "build_time": build_time(shard_stats, hands), "short_shards": short,
            "parts": part_counts(rows, shard_stats, parts)}


def _q(v, fmt: str) -> str:
    return " / ".join(format(x, fmt) for x in v) if v else "-"


def dataset_card(s: dict) -> str:
    """README.md of a dataset folder from its stats.json."""
    from .synth.cross_check import card_lines

    n_obj = len(s["objects"])
    lines = ["# Grasp dataset (mg_env, Multi-GraspSet style)", "",
             "Built by `python -m dataset_tools.build` (see docs/dataset.md). Files: `grasps.parquet` (one row per "
             "kept grasp), `conversations.jsonl` (LLaVA-style, rows referenced by `grasp_ids`), `bounds.json` "
             "(per-hand per-dimension bounds over the train split), `stats.json`, `shards/`.", "",
             f"Seed {s['seed']}; {n_obj} objects" + (f" of {len(s['categories'])} categories" if s.get("categories") else "")
             + (f"; {s['k']} grasps requested per object and hand" if s.get("k") else "") + ".", ""]
    if s.get("categories"):
        lines += ["## Size (paper Table 1 style)", "", "| | Hands | Objects | Grasps | Conversations |", "|---|---|---|---|---|",
                  f"| Multi-GraspSet (paper) | {PAPER['hands']} | {PAPER['objects']:,} | {PAPER['grasps']:,} | "
                  f"{PAPER['conversations']:,} |",
                  f"| this dataset | {len(s['hands'])} | {n_obj:,} | {s['n_grasps']:,} | {s['n_conversations']:,} |", ""]
    lines += ["## Per hand", "", "| Hand | Objects | Grasps | Conversations | Tested | Physics success | Acceptance |",
              "|---|---|---|---|---|---|---|"]
    for h, d in s["per_hand"].items():
        lines.append(f"| {h} | {d['objects']} | {d['grasps']} | {d['conversations']} | {d['tested']} | "
                     f"{d['physics_success']} | {d['acceptance']:.2f} |")
    tot = s["per_hand"].values()
    lines.append(f"| total | {n_obj} | {s['n_grasps']} | {s['n_conversations']} | "
                 f"{sum(d['tested'] for d in tot)} | {sum(d['physics_success'] for d in tot)} | - |")
    lines += ["", "Acceptance = kept / physically tested candidates (kept: env success and initial penetration "
              "<= 3 mm).", "", f"Conversation types: {s['by_type']}; levels: {s['by_level']}.", ""]
    lines += _quality_lines(s) + _time_lines(s) + _recheck_lines(s) + card_lines(s.get("cross_check", {}))
    lines += _short_lines(s) + _part_lines(s)
    return "\n".join(lines)


def _quality_lines(s: dict) -> list[str]:
    if not s.get("quality"):
        return []
    lines = ["## Quality per hand (10th percentile / median / 90th percentile of the kept grasps)", "",
             "| Hand | Q1 | Penetration (cm) | Drift under load (mm) | Fingers in contact |", "|---|---|---|---|---|"]
    for h, d in s["quality"].items():
        drift = [1000 * x for x in d["drift"]] if d["drift"] else None
        lines.append(f"| {h} | {_q(d['q1'], '.3f')} | {_q(d['penetration_cm'], '.2f')} | {_q(drift, '.1f')} | "
                     f"{_q(d['fingers'], '.0f')} |")
    return lines + ["", "Q1 (mg_env.metrics: the largest wrench ball in the hull of the contact wrenches, point "
                    "contacts with friction) is 0 for a two-finger grasp: two point contacts cannot resist a torque "
                    "about the line through them, which physics (the load test that kept every grasp) may still hold.", ""]


def _time_lines(s: dict) -> list[str]:
    if not s.get("build_time"):
        return []
    lines = ["## Build time (core-seconds, summed over shards; one process per shard)", "",
             "| Hand | Generate | Physics filter | Annotate | Shard totals | Median shard | Slowest shard |",
             "|---|---|---|---|---|---|---|"]
    for h, d in s["build_time"].items():
        lines.append(f"| {h} | {d['generate']:,.0f} | {d['filter']:,.0f} | {d['annotate']:,.0f} | {d['total']:,.0f} | "
                     f"{d['median_shard']:.1f} | {d['max_shard']:,.0f} |")
    lines += ["", "A shard's total is its wall time (asset loading included); a total far above its phases "
              "means the process waited (a suspended machine), not work.", ""]
    return lines


def _recheck_lines(s: dict) -> list[str]:
    r = s.get("recheck")
    if not r:
        return []
    lines = ["## Re-check in fresh envs", "", "A random sample of kept grasps, each re-simulated by `env.step` in a "
             "new env (a fresh SAPIEN scene, as a user loads it): anything below 1.00 is a determinism bug.", "",
             "| Hand | Re-simulated | Held again |", "|---|---|---|"]
    lines += [f"| {h} | {d['n']} | {d['success']:.2f} |" for h, d in r.items()]
    return lines + [""]


def _short_lines(s: dict) -> list[str]:
    short = s.get("short_shards") or s.get("empty_shards")
    if not short:
        return []
    title = f"## Pairs with fewer than {s['k']} grasps" if s.get("k") else "## Shards without grasps"
    lines = [title, "", "| Shard | Kept | Candidates | Tested | Why |", "|---|---|---|---|---|"]
    lines += [f"| {e['shard']} | {e.get('kept', 0)} | {e['candidates']} | {e['tested']} | {e['why']} |" for e in short]
    return lines + [""]


def _part_lines(s: dict) -> list[str]:
    parts = s.get("parts")
    if not parts:
        return []
    hands = s["hands"]
    lines = ["## Grasps per part (objects with two or more parts)", "",
             "Kept grasps touching each part (a grasp may touch several); for a part with none, why.", ""]
    for h in hands:
        cells = [c for by_hand in parts.values() for c in by_hand.get(h, {}).values()]
        lines.append(f"- {h}: {sum(c['kept'] > 0 for c in cells)} of {len(cells)} parts have at least one grasp")
    lines += ["",
             "| Object | Part | " + " | ".join(hands) + " |", "|---|---|" + "---|" * len(hands)]
    for o, by_hand in parts.items():
        names = list(next(iter(by_hand.values())))
        for p in names:
            cells = []
            for h in hands:
                c = by_hand.get(h, {}).get(p)
                cells.append("-" if c is None else str(c["kept"]) + (f" ({c['why']})" if c.get("why") else ""))
            lines.append(f"| {o} | {p} | " + " | ".join(cells) + " |")
    return lines + [""]

