"""The dataset card: what a finished build holds, how it was made and how good it is, in README.md.

Every number comes from the shards' stats and the merged rows (`card_stats`, merged into the build's
stats.json), so the card of a dataset can be regenerated from its folder:

    python -m dataset_tools.card DIR [DIR ...]

The card is summary tables (size next to the paper's, per hand, per split, conversations, the
re-check, the second judge, coverage of the object-hand pairs, quality, build time, parts). A list
too long to read in a card (more than `INLINE_ROWS` rows: every pair short of the requested grasps
with its reason, every part's count) goes to a CSV beside it, `pairs.csv` / `parts.csv` (written by
`write_card`, linked from the card); shorter lists are in the card itself. The CSVs are views of
stats.json (which the manifest checks), so they are not in the manifest.
"""
from __future__ import annotations

import csv
import io
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np

# Multi-GraspLLM, Table 1: Multi-GraspSet (3 hands, 2.1k objects, 120k grasps, 1M conversations)
PAPER = {"hands": 3, "objects": 2100, "grasps": 120_000, "conversations": 1_000_000}
GENERATOR_WORDS = {"dexopt": "optimiser", "antipodal": "antipodal sampler"}  # synth/generate.py's names
QUANTILES = (0.1, 0.5, 0.9)  # the quality distribution: 10th percentile, median, 90th percentile
SPLITS = ("train", "val", "test")
INLINE_ROWS = 20  # a list with more rows than this goes to a CSV beside the card
PAIRS_CSV, PARTS_CSV = "pairs.csv", "parts.csv"
PAIR_FIELDS = ("pair", "object", "hand", "kept", "candidates", "tested", "why")
PART_FIELDS = ("object", "part", "hand", "kept", "why")
TYPES, LEVELS = ("single", "mix", "cross_hand"), ("low", "mid", "high")  # mg_env.datasets.conversations


def _in_order(d: dict, order) -> list:
    """`d`'s items in the order of `order` first (stats.json stores its keys sorted), then the rest."""
    order = list(order)
    return sorted(d.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order))


def empty_shard_reason(s: dict) -> str:
    """Why a shard kept no grasp, in words (for the log and the dataset card)."""
    if s["n_candidates"] == 0:
        gen = (s.get("synthesis") or {}).get("generator")
        why = f"the {GENERATOR_WORDS.get(gen, 'generator')} produced no candidates"
        measured = (s.get("synthesis") or {}).get("no_candidates")  # the sampler's own finding, when it gave one
        if measured:
            return f"{why}: {measured}"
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


def split_counts(rows: list[dict], hands: list[str]) -> dict:
    """Per split (of the objects, mg_env.objects): objects with at least one kept grasp, and grasps per hand."""
    out = {}
    for sp in SPLITS:
        rs = [r for r in rows if r["split"] == sp]
        out[sp] = {"objects": len({r["object_id"] for r in rs}),
                   "grasps": {h: sum(1 for r in rs if r["hand"] == h) for h in hands}}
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


def source_counts(shard_stats: list[dict], k: int) -> dict:
    """Per object source (mg_env.objects.source_of): objects, and per hand grasps, tested candidates,
    acceptance and the pairs short of k grasps."""
    from mg_env.objects import source_of

    out: dict[str, dict] = {}
    for s in shard_stats:
        d = out.setdefault(source_of(s["object_id"]), {"objects": set(), "hands": {}})
        d["objects"].add(s["object_id"])
        c = d["hands"].setdefault(s["hand"], {"grasps": 0, "tested": 0, "pairs": 0, "short": 0})
        c["grasps"] += s["n_kept"]
        c["tested"] += s["n_tested"]
        c["pairs"] += 1
        c["short"] += int(bool(k) and s["n_kept"] < k)
    for d in out.values():
        d["objects"] = len(d["objects"])
        for c in d["hands"].values():
            c["acceptance"] = c["grasps"] / c["tested"] if c["tested"] else 0.0
    return dict(sorted(out.items()))


def card_stats(rows: list[dict], shard_stats: list[dict], parts: dict[str, list[str]], k: int, hands: list[str]) -> dict:
    """The card's measured sections (merged into the build's stats.json)."""
    short = [{"shard": f"{s['object_id']}__{s['hand']}", "kept": s["n_kept"], "candidates": s["n_candidates"],
              "tested": s["n_tested"], "why": short_reason(s)} for s in shard_stats if s["n_kept"] < k]
    return {"k": k, "categories": sorted({r["category"] for r in rows}), "quality": quality(rows, hands),
            "build_time": build_time(shard_stats, hands), "short_shards": short,
            "splits": split_counts(rows, hands), "parts": part_counts(rows, shard_stats, parts),
            "sources": source_counts(shard_stats, k)}


# --- the long lists: rows of pairs.csv / parts.csv -------------------------------------------------

def pair_rows(s: dict) -> list[dict]:
    """Every object-hand pair short of the requested grasps (or, for builds that did not record that,
    every pair without a grasp), with its counts and the measured reason."""
    listed = s.get("short_shards") if s.get("k") else None
    if listed is None:
        listed = s.get("empty_shards") or []
    out = []
    for e in listed:
        obj, _, hand = e["shard"].rpartition("__")
        out.append({"pair": e["shard"], "object": obj, "hand": hand, "kept": e.get("kept", 0),
                    "candidates": e["candidates"], "tested": e["tested"], "why": e["why"]})
    return out


def part_rows(s: dict) -> list[dict]:
    """Per part of every object with two or more parts and per hand: the kept grasps touching it, and why
    a part has none."""
    out = []
    for o, by_hand in (s.get("parts") or {}).items():
        for h in s["hands"]:
            for p, c in (by_hand.get(h) or {}).items():
                out.append({"object": o, "part": p, "hand": h, "kept": c["kept"], "why": c.get("why", "")})
    return out


def _csv(rows: list[dict], fields: tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


# --- the card ----------------------------------------------------------------------------------------

def _q(v, fmt: str) -> str:
    return " / ".join(format(x, fmt) for x in v) if v else "-"


def _table(header: list[str], rows: list[list]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
           ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def dataset_card(s: dict) -> str:
    """README.md of a dataset folder from its stats.json."""
    from .synth.cross_check import card_lines

    n_obj = len(s["objects"])
    long = [c for c, rows in ((PAIRS_CSV, pair_rows(s)), (PARTS_CSV, part_rows(s))) if len(rows) > INLINE_ROWS]
    lines = ["# Grasp dataset (mg_env, Multi-GraspSet style)", "",
             "Built by `python -m dataset_tools.build` (`mg-build`; docs/dataset.md). A dataset folder holds "
             "`grasps.parquet` (one row per kept grasp), `conversations.jsonl` (LLaVA-style, rows referenced by "
             "`grasp_ids`), `bounds.json` (per-hand per-dimension bounds over the train split), `stats.json` "
             "(every number of this card), `manifest.json` (counts and checksums, checked by `load_dataset`) and "
             "`shards/`." + (f" Lists too long for this card are in {' and '.join(f'`{c}`' for c in long)} beside it "
                             "(`python -m dataset_tools.card DIR` rewrites the card and them from stats.json)."
                             if long else ""), "",
             f"Seed {s['seed']}; {n_obj} objects" + (f" of {len(s['categories'])} categories" if s.get("categories") else "")
             + (f"; {s['k']} grasps requested per object and hand" if s.get("k") else "") + ".", ""]
    if s.get("categories"):
        lines += ["## Size (paper Table 1 style)", "", "| | Hands | Objects | Grasps | Conversations |", "|---|---|---|---|---|",
                  f"| Multi-GraspSet (paper) | {PAPER['hands']} | {PAPER['objects']:,} | {PAPER['grasps']:,} | "
                  f"{PAPER['conversations']:,} |",
                  f"| this dataset | {len(s['hands'])} | {n_obj:,} | {s['n_grasps']:,} | {s['n_conversations']:,} |", ""]
    lines += ["## Per hand", "", "| Hand | Objects | Grasps | Conversations | Tested | Physics success | Acceptance |",
              "|---|---|---|---|---|---|---|"]
    for h, d in _in_order(s["per_hand"], s["hands"]):
        lines.append(f"| {h} | {d['objects']} | {d['grasps']} | {d['conversations']} | {d['tested']} | "
                     f"{d['physics_success']} | {d['acceptance']:.2f} |")
    tot = s["per_hand"].values()
    lines.append(f"| total | {n_obj} | {s['n_grasps']} | {s['n_conversations']} | "
                 f"{sum(d['tested'] for d in tot)} | {sum(d['physics_success'] for d in tot)} | - |")
    lines += ["", "Objects: with at least one kept grasp. Acceptance = kept / physically tested candidates (kept: env "
              "success and initial penetration <= 3 mm).", ""]
    lines += _source_lines(s) + _split_lines(s) + _conversation_lines(s) + _rejudge_lines(s) + _recheck_lines(s)
    lines += card_lines(s.get("cross_check", {}))
    lines += _coverage_lines(s) + _quality_lines(s) + _time_lines(s) + _part_lines(s)
    return "\n".join(lines)


def _source_lines(s: dict) -> list[str]:
    src = s.get("sources")
    if not src or len(src) < 2:  # one source: the per-hand table says it all
        return []
    hands = s["hands"]
    rows = []
    for name, d in src.items():
        cells = []
        for h in hands:
            c = d["hands"].get(h)
            cells.append(f"{c['grasps']} ({c['acceptance']:.2f}; {c['short']} of {c['pairs']} short)" if c else "-")
        rows.append([name, d["objects"], *cells])
    return ["## Per object source", ""] + _table(["Source", "Objects", *hands], rows) + \
           ["", "Each cell: kept grasps (acceptance = kept / tested; object-hand pairs short of the requested "
            f"{s.get('k') or '-'} grasps, of the pairs built). Sources: mg_env.objects.source_of (procedural, real: "
            "mg_env/objects/real.py, imported).", ""]


def _split_lines(s: dict) -> list[str]:
    sp = s.get("splits")
    if not sp:
        return []
    hands = s["hands"]
    rows = [[name, d["objects"], *(d["grasps"].get(h, 0) for h in hands), sum(d["grasps"].values())]
            for name, d in sp.items()]
    return ["## Splits (by object)", ""] + _table(["Split", "Objects", *hands, "Grasps"], rows) + \
           ["", "Objects are split 80/10/10 by object within each category (mg_env.objects.split_of); primitives are "
            "train. Objects: with at least one kept grasp.", ""]


def _conversation_lines(s: dict) -> list[str]:
    t, lv = dict(_in_order(s.get("by_type") or {}, TYPES)), dict(_in_order(s.get("by_level") or {}, LEVELS))
    rows = [[f"type {' / '.join(t)}", " / ".join(f"{n:,}" for n in t.values())],
            [f"instruction level {' / '.join(lv)}", " / ".join(f"{n:,}" for n in lv.values())]]
    return ["## Conversations", ""] + _table(["Conversations", "Count"], rows) + [""]


def _quality_lines(s: dict) -> list[str]:
    if not s.get("quality"):
        return []
    lines = ["## Quality per hand (10th percentile / median / 90th percentile of the kept grasps)", "",
             "| Hand | Q1 | Penetration (cm) | Drift under load (mm) | Fingers in contact |", "|---|---|---|---|---|"]
    for h, d in _in_order(s["quality"], s["hands"]):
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
    for h, d in _in_order(s["build_time"], s["hands"]):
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
    lines += [f"| {h} | {d['n']} | {d['success']:.2f} |" for h, d in _in_order(r, s["hands"])]
    return lines + [""]


def _rejudge_lines(s: dict) -> list[str]:
    """What `dataset_tools.rejudge` kept of its source (survival and why the rest failed, per hand) and
    how often MuJoCo's single trial agreed with PhysX's on the grasps it re-judged."""
    r = s.get("rejudge")
    if not r:
        return []
    hands = [h for h in s["hands"] if h in r["per_hand"]]
    k = r.get("robust_k") or 0
    rule = (f"kept only if it held in the single trial and in all {k} perturbed trials of `mg_env.robust` "
            "(wrist +-1 mm / +-1 deg, friction and mass +-10 %, seeded by the grasp's own numbers)" if k else
            "kept if it held in the single trial")
    lines = [f"## Re-judged from {Path(r['source']).name}", "",
             f"Every grasp of the source went through `env.step` again (`python -m dataset_tools.rejudge`, "
             f"pinned object geometry, geometric initial penetration, clear start) and was {rule}.", "",
             "| Hand | Before | Kept | Survival | Most common failures |", "|---|---|---|---|---|"]
    for h in hands:
        d = r["per_hand"][h]
        top = ", ".join(f"{why} ({n})" for why, n in sorted(d["failures"].items(), key=lambda kv: -kv[1])[:3])
        lines.append(f"| {h} | {d['before']} | {d['after']} | {d['survival']:.2f} | {top} |")
    eng = [(h, r["per_hand"][h]["engines"]) for h in hands if "engines" in r["per_hand"][h]]
    if eng:
        lines += ["", "Engine agreement on the source's grasps (the single trial of each engine, the same protocol):", "",
                  "| Hand | Grasps | PhysX = MuJoCo | Past the penetration rule | PhysX = MuJoCo there | "
                  "MuJoCo holds too (of PhysX-held) | MuJoCo holds, PhysX drops |", "|---|---|---|---|---|---|---|"]
        for h, e in eng:
            lines.append(f"| {h} | {e['tested']} | {e['agreement']:.2f} | {e['past_penetration']} | "
                         f"{e['agreement_past_penetration']:.2f} | {e['both_held']}/{e['physx_held']} | "
                         f"{e['mujoco_held_physx_rejected']}/{e['physx_rejected_past_penetration']} |")
    return lines + [""]


def _empty_kind(why: str) -> str:
    if "produced no candidates" in why:
        return "no candidates" + (" (wider than the gripper opens)" if "opens" in why else "")
    if why.startswith("none of the"):
        return "no candidate selected for a test"
    return "tested, none held"


_FAILURE = re.compile(r"(.+?) \((\d+)\)(?:, |$)")


def _short_failures(rows: list[dict]) -> dict[str, Counter]:
    """Per hand: the physics failures each short pair lists (its three most common), summed."""
    out: dict[str, Counter] = {}
    for r in rows:
        _, _, tail = r["why"].partition("most common failures: ")
        for m in _FAILURE.finditer(tail):
            out.setdefault(r["hand"], Counter())[m.group(1)] += int(m.group(2))
    return out


def _coverage_lines(s: dict) -> list[str]:
    rows = pair_rows(s)
    if not rows:
        return []
    hands, k = s["hands"], s.get("k")
    link = f"[`{PAIRS_CSV}`]({PAIRS_CSV})"
    if k and s.get("short_shards") is not None:
        lines = [f"## Pairs with fewer than {k} grasps", ""]
        n_obj = len(s["objects"])
        table = []
        for h in hands:
            kept = [r["kept"] for r in rows if r["hand"] == h]
            table.append([h, n_obj, n_obj - len(kept), sum(0 < x < k for x in kept), sum(x == 0 for x in kept)])
        table.append(["total", *(sum(r[i] for r in table) for i in (1, 2, 3, 4))])
        lines += _table(["Hand", "Pairs", f"All {k}", f"1 to {k - 1}", "None"], table) + [""]
    else:
        lines = ["## Shards without grasps", ""]
    empty = [r for r in rows if r["kept"] == 0]
    if empty:
        kinds = sorted({_empty_kind(r["why"]) for r in empty})
        lines += _table(["Why a pair has no grasp", *hands],
                        [[kd, *(sum(1 for r in empty if r["hand"] == h and _empty_kind(r["why"]) == kd) for h in hands)]
                         for kd in kinds]) + [""]
    fails = _short_failures(rows)
    if fails:
        total = sum(fails.values(), Counter())
        lines += ["Most common physics failures of these pairs (each pair's three most common, summed):", ""]
        lines += _table(["Failure", *hands], [[f, *(fails.get(h, Counter())[f] for h in hands)]
                                              for f, _ in total.most_common(6)]) + [""]
    if len(rows) <= INLINE_ROWS:
        lines += ["| Shard | Kept | Candidates | Tested | Why |", "|---|---|---|---|---|"]
        lines += [f"| {r['pair']} | {r['kept']} | {r['candidates']} | {r['tested']} | {r['why']} |" for r in rows]
        lines += [""]
    else:
        lines += [f"Every one of these {len(rows)} pairs, with its counts and the measured reason: {link} "
                  f"(columns {', '.join(PAIR_FIELDS)}).", ""]
    return lines


def _part_kind(why: str) -> str:
    return "none of its tested candidates held" if re.fullmatch(r"none of \d+ tested held", why) else why


def _part_lines(s: dict) -> list[str]:
    rows = part_rows(s)
    if not rows:
        return []
    hands = s["hands"]
    lines = ["## Grasps per part (objects with two or more parts)", "",
             "Kept grasps touching each part (a grasp may touch several); for a part with none, why.", ""]
    table = [["parts with at least one grasp",
              *(f"{sum(1 for r in rows if r['hand'] == h and r['kept'])} of {sum(1 for r in rows if r['hand'] == h)}"
                for h in hands)]]
    kinds = Counter(_part_kind(r["why"]) for r in rows if not r["kept"] and r["why"])
    table += [[f"none: {kd}", *(sum(1 for r in rows if r["hand"] == h and not r["kept"] and _part_kind(r["why"]) == kd)
                                for h in hands)] for kd, _ in kinds.most_common()]
    lines += _table(["Parts", *hands], table) + [""]
    if len(rows) <= INLINE_ROWS:
        lines += ["| Object | Part | " + " | ".join(hands) + " |", "|---|---|" + "---|" * len(hands)]
        for o, by_hand in s["parts"].items():
            for p in next(iter(by_hand.values())):
                cells = []
                for h in hands:
                    c = by_hand.get(h, {}).get(p)
                    cells.append("-" if c is None else str(c["kept"]) + (f" ({c['why']})" if c.get("why") else ""))
                lines.append(f"| {o} | {p} | " + " | ".join(cells) + " |")
        lines += [""]
    else:
        lines += [f"Every part and hand ({len(rows)} rows), with the kept grasps touching it and why a part has none: "
                  f"[`{PARTS_CSV}`]({PARTS_CSV}) (columns {', '.join(PART_FIELDS)}).", ""]
    return lines


# --- writing ---------------------------------------------------------------------------------------

def write_card(out: str | Path, stats: dict) -> Path:
    """README.md of the dataset folder `out` and, for a list too long for it, pairs.csv / parts.csv beside
    it (the card links them; a CSV that the card no longer needs is removed)."""
    from mg_env.cache import atomic_write_bytes

    out = Path(out)
    for name, rows, fields in ((PAIRS_CSV, pair_rows(stats), PAIR_FIELDS), (PARTS_CSV, part_rows(stats), PART_FIELDS)):
        if len(rows) > INLINE_ROWS:
            atomic_write_bytes(out / name, _csv(rows, fields).encode())
        else:
            (out / name).unlink(missing_ok=True)
    atomic_write_bytes(out / "README.md", dataset_card(stats).encode())
    return out / "README.md"


def folder_stats(root: Path) -> dict:
    """A dataset folder's stats.json with what older builds did not store filled in (in memory only):
    the per-split counts from grasps.parquet, the re-check from recheck.json."""
    s = json.loads((root / "stats.json").read_text())
    if "splits" not in s and (root / "grasps.parquet").exists():
        from mg_env.datasets import read_rows

        s["splits"] = split_counts(read_rows(root / "grasps.parquet"), s["hands"])
    if "recheck" not in s and (root / "recheck.json").exists():
        s["recheck"] = json.loads((root / "recheck.json").read_text())
    if "rejudge" not in s and (root / "rejudge.json").exists():
        s["rejudge"] = json.loads((root / "rejudge.json").read_text())
    return s


def refresh_manifest_card(root: Path) -> bool:
    """After the card of a finished dataset was rewritten: README.md's size and sha256 in manifest.json
    (`mg_env.datasets.file_digest`); nothing else in the manifest changes. False when there is none."""
    from mg_env.cache import atomic_write_bytes
    from mg_env.datasets import MANIFEST, file_digest

    path = root / MANIFEST
    if not path.exists():
        return False
    doc = json.loads(path.read_text())
    doc["files"]["README.md"] = file_digest(root / "README.md")
    atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())  # as write_manifest
    return True


def main(argv: list[str] | None = None) -> int:
    from mg_env.cli import Parser, UsageError

    p = Parser(description="Rewrite the card (README.md, pairs.csv, parts.csv) of dataset folders "
                           "from their stats.json, and README.md's checksum in their manifest.")
    p.add_argument("dirs", nargs="+", type=Path, help="dataset folders (each with a stats.json)")
    a = p.parse_args(argv)
    for root in a.dirs:
        if not (root / "stats.json").is_file():
            raise UsageError(f"dirs: {root} has no stats.json (not a dataset folder)")
    for root in a.dirs:
        card = write_card(root, folder_stats(root))
        note = "; manifest updated" if refresh_manifest_card(root) else ""
        print(f"{card}: {len(card.read_text().splitlines())} lines{note}")
    return 0


if __name__ == "__main__":
    from mg_env.cli import run

    raise SystemExit(run(main))
