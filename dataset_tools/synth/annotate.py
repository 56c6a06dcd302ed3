"""Annotation of kept grasps: `mg_env.metrics.grasp_metrics` (penetration, Q1, contact record and
its detailed / general texts), flattened into JSON-friendly columns.

The contacts, their texts and Q1 describe the hand AS THE SIMULATION CLOSED IT on the object
(`info["closed_grasp"]` of the env step that accepted the grasp): that is the state that held the
object. The commanded grasp stops short of the squeeze, and its contacts can miss fingers that
only touched while closing ("one finger touches the body" for a five-finger hold). Penetration
is measured on the commanded (stored) grasp, as the paper's Pen-d.
"""
from __future__ import annotations

from mg_env.grasp import Grasp
from mg_env.metrics import grasp_metrics

ANNOTATED_STATE = "closed"  # which hand state the contact columns describe


def annotate(grasp: Grasp, asset, closed: Grasp | None = None) -> dict:
    """Columns for one kept grasp; `closed` (the simulated closed hand) is annotated when given."""
    m = grasp_metrics(grasp.spec, grasp, asset)
    c = m if closed is None else grasp_metrics(closed.spec, closed, asset)
    rec = c["contacts"]
    parts = sorted({p for ps in rec.get("fingers", {}).values() for p in ps} | set(rec.get("palm", [])))
    return {
        "penetration_cm": float(m["penetration_cm"]),
        "q1": None if c.get("q1") is None else float(c["q1"]),
        "contacts": rec,
        "contact_fingers": {f: list(ps) for f, ps in rec.get("fingers", {}).items()},
        "contact_parts": parts,
        "contact_text_detailed": c["contact_text_detailed"],
        "contact_text_general": c["contact_text_general"],
    }
