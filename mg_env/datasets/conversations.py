"""Conversations (LLaVA-style) at the paper's three instruction levels and three types.

Levels: "low" (object + hand), "mid" (+ the part most fingers touch), "high" (+ per-finger
contacts, the detailed or general contact text). Types: "single" (one grasp question, one answer),
"mix" (describe the object, then grasp it), "cross_hand" (grasp with one hand, then with another).
Answers hold the grasp as `<hand:NAME> <grasp>v1 v2 ...</grasp>`, each value printed with
`format_value` (5 decimals); `parse_answer` gives back exactly the stored vector (stored vectors
are rounded to the same 5 decimals, see mg_env.grasp.DECIMALS).

`rewrite` (off by default) is the hook for an external LLM that rewrites the human turns of a
conversation; it gets (text, context dict) and returns text. Answers are never rewritten.
"""
from __future__ import annotations

import re
from typing import Callable

import numpy as np

from mg_env.hands import get_hand

from .phrasings import load_phrasings

LEVELS = ("low", "mid", "high")
TYPES = ("single", "mix", "cross_hand")
POINT_TOKEN = "<point>"
_ARTICLE = re.compile(r"\b([Aa]) ([AEIOU])")
_ANSWER_RE = re.compile(r"<hand:([a-z0-9_]+)>\s*<grasp>([^<]*)</grasp>")


def format_value(x: float) -> str:
    s = f"{float(x):.5f}"
    return "0.00000" if s == "-0.00000" else s


def canonical(v) -> np.ndarray:
    """The stored form of a grasp vector: float64 values with 5 decimals."""
    return np.array([float(format_value(x)) for x in np.asarray(v, dtype=np.float64)])


def grasp_placeholder(hand: str, v) -> str:
    return f"<hand:{hand}> <grasp>" + " ".join(format_value(x) for x in v) + "</grasp>"


def parse_answer(text: str) -> list[tuple[str, np.ndarray]]:
    """All (hand, vector) grasps in a text; raises when a vector has the wrong length."""
    out = []
    for hand, body in _ANSWER_RE.findall(text):
        v = np.array([float(t) for t in body.split()], dtype=np.float64)
        spec = get_hand(hand)
        if len(v) != spec.grasp_dim:
            raise ValueError(f"grasp for {hand} has {len(v)} values, expected {spec.grasp_dim}")
        out.append((hand, v))
    return out


def _pretty(s: str) -> str:
    return s.replace("_", " ")


def _and(items: list[str]) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _lower_first(s: str) -> str:
    s = s.strip().rstrip(".")
    return s[:1].lower() + s[1:]


def main_part(row: dict) -> str | None:
    """The part touched by most fingers (ties: alphabetical), or None when no finger touches."""
    count: dict[str, int] = {}
    for parts in row["contact_fingers"].values():
        for p in parts:
            count[p] = count.get(p, 0) + 1
    if not count:
        return None
    return sorted(count, key=lambda p: (-count[p], p))[0]


class ConversationMaker:
    def __init__(self, phrasings: dict | None = None, rewrite: Callable[[str, dict], str] | None = None):
        self.t = phrasings or load_phrasings()
        self.rewrite = rewrite

    def _fill(self, rng, key: str, **slots) -> str:
        tpl = self.t[key][int(rng.integers(len(self.t[key])))]
        return _ARTICLE.sub(lambda m: m.group(1) + "n " + m.group(2), tpl.format(**slots))

    def levels_for(self, row: dict) -> list[str]:
        return ["low", "mid", "high"] if main_part(row) else ["low"]

    def grasp_turn(self, rng, row: dict, level: str, first: bool = True) -> tuple[str, str, list[str]]:
        spec = get_hand(row["hand"])
        obj = _pretty(row["category"])
        slots = {"object": obj, "hand": spec.title}
        parts: list[str] = []
        if level == "low":
            q = self._fill(rng, "grasp_low", **slots)
        elif level == "mid":
            part = main_part(row)
            parts = [part]
            q = self._fill(rng, "grasp_mid", part=_pretty(part), **slots)
        else:
            texts = [row["contact_text_detailed"]] + ([row["contact_text_general"]] if row.get("contact_text_general") else [])
            ctext = texts[int(rng.integers(len(texts)))]
            parts = sorted(row["contact_parts"])
            q = self._fill(rng, "grasp_high", contacts=_lower_first(ctext), **slots)
        a = self._fill(rng, "answer", grasp=grasp_placeholder(spec.name, row["grasp"]), **slots)
        return q, a, parts

    def make(self, rng, rows: list[dict], kind: str, level: str, part_names: list[str], conv_id: str) -> dict:
        """One conversation about rows[0] (and rows[1] for "cross_hand")."""
        row = rows[0]
        turns: list[tuple[str, str]] = []
        mentioned: list[str] = []
        if kind == "mix":
            obj = _pretty(row["category"])
            names = [_pretty(p) for p in part_names]
            with_articles = [("an " if n[0] in "aeiou" else "a ") + n for n in names]
            d_a = self._fill(rng, "describe_a", object=obj, parts=_and(with_articles),
                             n_parts=f"{len(names)} part" + ("s" if len(names) != 1 else ""))
            turns.append((self._fill(rng, "describe_q"), d_a))
            mentioned += list(part_names)
        q, a, parts = self.grasp_turn(rng, row, level)
        mentioned += parts
        turns.append((q, a))
        if kind == "cross_hand":
            other = rows[1]
            spec = get_hand(other["hand"])
            q2 = self._fill(rng, "cross_hand", object=_pretty(other["category"]), hand=spec.title)
            a2 = self._fill(rng, "answer", grasp=grasp_placeholder(spec.name, other["grasp"]),
                            object=_pretty(other["category"]), hand=spec.title)
            turns.append((q2, a2))
        ctx = {"object_id": row["object_id"], "category": row["category"], "level": level, "type": kind}
        conv = []
        for k, (q, a) in enumerate(turns):
            if self.rewrite is not None:
                q = self.rewrite(q, ctx)
            conv.append({"from": "human", "value": (POINT_TOKEN + "\n" + q) if k == 0 else q})
            conv.append({"from": "gpt", "value": a})
        return {"id": conv_id, "object_id": row["object_id"], "type": kind, "level": level,
                "hands": [r["hand"] for r in rows[: 2 if kind == "cross_hand" else 1]],
                "grasp_ids": [r["grasp_id"] for r in rows[: 2 if kind == "cross_hand" else 1]],
                "parts_mentioned": sorted(set(mentioned)), "conversations": conv}


def make_conversations(rows: list[dict], part_names: dict[str, list[str]], seed: int,
                       qa_range: tuple[int, int] = (5, 10), rewrite=None, phrasings=None) -> list[dict]:
    """5-10 conversations per grasp row (deterministic for a seed and row order)."""
    maker = ConversationMaker(phrasings, rewrite)
    rng = np.random.default_rng(seed)
    by_obj: dict[str, list[dict]] = {}
    for r in rows:
        by_obj.setdefault(r["object_id"], []).append(r)
    out = []
    for r in rows:
        others = [o for o in by_obj[r["object_id"]] if o["hand"] != r["hand"]]
        kinds = ["single", "mix"] + (["cross_hand"] if others else [])
        n = int(rng.integers(qa_range[0], qa_range[1] + 1))
        for k in range(n):
            kind = kinds[int(rng.integers(len(kinds)))]
            levels = maker.levels_for(r)
            level = levels[k % len(levels)] if k < len(levels) else levels[int(rng.integers(len(levels)))]
            pair = [r] + ([others[int(rng.integers(len(others)))]] if kind == "cross_hand" else [])
            out.append(maker.make(rng, pair, kind, level, part_names[r["object_id"]], f"{r['grasp_id']}#{k}"))
    return out
