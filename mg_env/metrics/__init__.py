"""Grasp metrics of the paper (Table 2) and contact annotation (section 3.1).

- `chamfer_cm(a, b)`: Chamfer distance between two grasps' hand point clouds (cm).
- `penetration_cm(spec, grasp, asset)`: max hand/object penetration depth (cm).
- `q1(spec, grasp, asset)`: epsilon quality of the contact wrenches.
- `contact_record(spec, grasp, asset)` + `contact_text_detailed` / `contact_text_general`.
- `grasp_metrics(spec, grasp, asset)`: all of it as a JSON-friendly dict, for env `info`.

All grasps are in the object frame (the asset's canonical frame). Conventions: docs/metrics.md.
"""
from __future__ import annotations

from .chamfer import chamfer_cm, chamfer_points_cm
from .contacts import (CONTACT_EPS, ContactRecord, LinkContact, annotate_contacts, contact_record,
                       contact_text_detailed, contact_text_general)
from .geometry import as_spec_and_vector, object_query, posed_hand
from .penetration import penetration_cm, penetration_from_posed, points_in_hand_depth_cm, points_in_object_depth_cm
from .quality import MAX_PENETRATION_CM, contact_wrenches, grasp_contacts, q1, q1_from_contacts, q1_from_wrenches


def grasp_metrics(spec, grasp, asset, *, with_q1: bool = True) -> dict:
    """Penetration, contacts (record + both texts) and Q1 of `grasp` as placed on `asset`.

    Returns {"penetration_cm", "hand_in_object_cm", "object_in_hand_cm", "contacts" (dict of
    `ContactRecord`), "contact_text_detailed", "contact_text_general" (None when the contacting
    fingers touch more than one part, or none), "q1" (None when with_q1=False)}.
    """
    s, v = as_spec_and_vector(grasp, spec)
    ph = posed_hand(s, v)
    sd = object_query(asset).signed_distance(ph.points)
    pen = penetration_from_posed(ph, asset, sd)
    rec = annotate_contacts(ph, asset, sd)
    out = dict(pen)
    out["contacts"] = rec.to_dict()
    out["contact_text_detailed"] = contact_text_detailed(rec)
    out["contact_text_general"] = contact_text_general(rec)
    out["q1"] = q1(s, v, asset, pen["penetration_cm"], _posed=ph, _hand_sd=sd) if with_q1 else None
    return out


__all__ = [
    "CONTACT_EPS", "MAX_PENETRATION_CM", "ContactRecord", "LinkContact", "annotate_contacts", "chamfer_cm",
    "chamfer_points_cm", "contact_record", "contact_text_detailed", "contact_text_general", "contact_wrenches",
    "grasp_contacts", "grasp_metrics", "penetration_cm", "penetration_from_posed", "points_in_hand_depth_cm",
    "points_in_object_depth_cm", "q1", "q1_from_contacts", "q1_from_wrenches",
]
