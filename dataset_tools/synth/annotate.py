"""Annotation of kept grasps: `mg_env.metrics.grasp_metrics` (penetration, Q1, contact record and
its detailed / general texts), flattened into JSON-friendly columns."""
from __future__ import annotations

from mg_env.grasp import Grasp
from mg_env.metrics import grasp_metrics


def annotate(grasp: Grasp, asset) -> dict:
    m = grasp_metrics(grasp.spec, grasp, asset)
    rec = m["contacts"]
    parts = sorted({p for ps in rec.get("fingers", {}).values() for p in ps} | set(rec.get("palm", [])))
    return {
        "penetration_cm": float(m["penetration_cm"]),
        "q1": None if m.get("q1") is None else float(m["q1"]),
        "contacts": rec,
        "contact_fingers": {f: list(ps) for f, ps in rec.get("fingers", {}).items()},
        "contact_parts": parts,
        "contact_text_detailed": m["contact_text_detailed"],
        "contact_text_general": m["contact_text_general"],
    }
