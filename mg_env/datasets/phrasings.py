"""The phrasing table: templates with {slots}, in JSON, user-extensible.

Sources, merged in order (lists with the same key are concatenated): `assets/phrasings/*.json`
(package data, sorted by name), then the files named in the MG_PHRASINGS environment variable (os.pathsep
separated), then `extra` paths passed by the caller.
"""
from __future__ import annotations

import json
import os
import string
from pathlib import Path

from mg_env.paths import asset_path

PHRASING_DIR = asset_path("phrasings")  # shipped data (mg_env.paths)
KEYS = ("grasp_low", "grasp_mid", "grasp_high", "answer", "describe_q", "describe_a", "cross_hand")
SLOTS = {"object", "hand", "part", "contacts", "parts", "n_parts", "grasp"}


def load_phrasings(extra: list[str | Path] = ()) -> dict[str, list[str]]:
    sources = sorted((f for f in PHRASING_DIR.iterdir() if f.name.endswith(".json")), key=lambda f: f.name)
    sources += [Path(p) for p in os.environ.get("MG_PHRASINGS", "").split(os.pathsep) if p]
    sources += [Path(p) for p in extra]
    table: dict[str, list[str]] = {k: [] for k in KEYS}
    for f in sources:
        doc = json.loads(f.read_text())
        for k, v in doc.items():
            if k.startswith("_"):
                continue
            if not isinstance(v, list):
                raise ValueError(f"{f}: phrasing key {k!r} must map to a list of strings")
            for t in v:
                bad = {s for _, s, _, _ in string.Formatter().parse(t) if s} - SLOTS
                if bad:
                    raise ValueError(f"{f}: template {t!r} uses unknown slot(s) {sorted(bad)}; allowed {sorted(SLOTS)}")
            table.setdefault(k, []).extend(v)
    empty = [k for k in KEYS if not table[k]]
    if empty:
        raise ValueError(f"phrasing table has no templates for {empty}")
    return table
