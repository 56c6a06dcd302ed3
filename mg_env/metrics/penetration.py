"""Penetration depth between hand and object (the paper's Pen-d, in cm)."""
from __future__ import annotations

import numpy as np

from .geometry import PosedHand, as_spec_and_vector, hand_signed_distance, object_query, posed_hand

AABB_MARGIN = 0.01  # m: object points farther than this from the hand's bounding box are skipped


def points_in_object_depth_cm(points: np.ndarray, asset) -> float:
    """Max depth (cm) of object-frame `points` (m) inside the asset mesh; 0 when none is inside.
    Depth = -signed distance from open3d's RaycastingScene (exact for watertight meshes)."""
    sd = object_query(asset).signed_distance(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    return float(max(0.0, -sd.min(initial=0.0)) * 100.0)


def points_in_hand_depth_cm(spec, poses: dict[str, np.ndarray], points: np.ndarray) -> float:
    """Max depth (cm) of object-frame `points` inside the hand's volume (union of its collision
    geoms, analytic; depth = the largest depth into any single geom)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sd = hand_signed_distance(spec, poses, pts, inside_only=True)
    return float(max(0.0, -sd.min(initial=0.0)) * 100.0)


def penetration_from_posed(ph: PosedHand, asset, hand_sd: np.ndarray | None = None) -> dict:
    """Both directions for a posed hand; `hand_sd` = object signed distances of ph.points if known."""
    q = object_query(asset)
    sd = q.signed_distance(ph.points) if hand_sd is None else hand_sd
    hand_in_obj = max(0.0, -sd.min()) * 100.0
    lo, hi = ph.points.min(0) - AABB_MARGIN, ph.points.max(0) + AABB_MARGIN
    near = q.points[np.all((q.points >= lo) & (q.points <= hi), axis=1)]
    obj_in_hand = points_in_hand_depth_cm(ph.spec, ph.poses, near) if len(near) else 0.0
    return {"hand_in_object_cm": float(hand_in_obj), "object_in_hand_cm": float(obj_in_hand),
            "penetration_cm": float(max(hand_in_obj, obj_in_hand))}


def penetration_cm(spec, grasp, asset) -> float:
    """Max penetration depth (cm): of the 2048 hand surface points inside the object mesh, and of
    the object's surface points (Asset.point_cloud(8192)) inside the hand's collision geoms."""
    s, v = as_spec_and_vector(grasp, spec)
    return penetration_from_posed(posed_hand(s, v), asset)["penetration_cm"]
