"""Penetration depth between hand and object (the paper's Pen-d, in cm)."""
from __future__ import annotations

import numpy as np

from .geometry import PosedHand, as_spec_and_vector, hand_signed_distance, hull_planes, object_query, posed_hand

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


# --- the initial-penetration rule: the hand's collision shapes against the object's collision model ---
HULL_SAMPLES = 8192  # points on the collision model's surface, area-weighted, per object: ~3 mm apart on
#                      a 10 cm object, so a flat face pressed into a 7-10 mm fingertip reads its depth
#                      to ~0.3 mm (the depth profile is flat near the deepest point)
NEAR_SURFACE = 0.01  # m: a piece's point farther than this from every hand surface point is not tested
#                      against the hand's geoms. Where a piece is deeper in the hand than this, its surface
#                      crosses the hand's nearer, so the reading is exact to sampling up to ~1 cm and
#                      about 1 cm or more beyond (a wrist 3 cm inside a cube reads 1.0 cm): the 3 mm
#                      rule's verdict is the same.
HULL_SEED = 0


class CollisionModel:
    """An asset's convex pieces as half-spaces (depth of a point inside a convex piece = its distance
    to the nearest face plane: exact) and as surface samples (for the pieces' faces inside the hand)."""

    def __init__(self, hulls: list[np.ndarray]):
        import trimesh

        pieces = [trimesh.Trimesh(np.asarray(h, dtype=np.float64), process=False).convex_hull for h in hulls]
        self.planes = [hull_planes(m) for m in pieces]
        self.boxes = [np.asarray(m.bounds) for m in pieces]  # a point outside a piece's box is outside the piece
        merged = trimesh.util.concatenate(pieces)
        self.points = np.asarray(trimesh.sample.sample_surface(merged, HULL_SAMPLES, seed=HULL_SEED)[0])
        self.lo, self.hi = merged.bounds

    def depth(self, pts: np.ndarray) -> np.ndarray:
        """(N,) depth (m) of points inside the union of the pieces (the deepest piece), 0 outside."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(pts))
        for P, (lo, hi) in zip(self.planes, self.boxes):
            near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
            if len(near):
                d = -(pts[near] @ P[:, :3].T - P[:, 3]).max(1)  # > 0 inside this piece
                out[near] = np.maximum(out[near], d)
        return out


def collision_model(asset) -> CollisionModel:
    """The cached `CollisionModel` of `asset` (stored on the asset, rebuilt if its hulls change)."""
    c = asset.__dict__.get("_mg_collision_model")
    hulls = asset.collision_hulls
    if c is None or c[0] is not hulls:
        c = (hulls, CollisionModel(hulls))
        asset.__dict__["_mg_collision_model"] = c
    return c[1]


def initial_penetration(spec, grasp, asset) -> float:
    """Depth (m) of the hand's collision shapes in the object's collision model, the hand posed at
    `grasp`: the deeper of (a) the hand's surface points inside the convex pieces (exact depths) and
    (b) the pieces' surface samples inside the hand's geoms (exact analytic depths). Both engines'
    contact reports understate it (a contact's separation is not a depth; PhysX reported 0 mm for a
    fingertip 3-4 mm deep); this is what the rule `PhysicsConfig.max_initial_penetration` judges."""
    s, v = as_spec_and_vector(grasp, spec)
    ph = posed_hand(s, v)
    cm = collision_model(asset)
    hand_in = float(cm.depth(ph.points).max(initial=0.0))
    lo, hi = ph.points.min(0) - AABB_MARGIN, ph.points.max(0) + AABB_MARGIN
    near = cm.points[np.all((cm.points >= lo) & (cm.points <= hi), axis=1)]
    # the pieces' points inside the hand's geoms, then (NEAR_SURFACE) only those near the hand's surface:
    # in this order the nearest-point query runs on the few points inside, not on every point near the hand
    sd = hand_signed_distance(s, ph.poses, near, inside_only=True)
    inside = sd < 0
    if not inside.any():
        return hand_in
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ph.points).query(near[inside], distance_upper_bound=NEAR_SURFACE)
    obj_in = float(max(0.0, -sd[inside][np.isfinite(d)].min(initial=0.0)))
    return max(hand_in, obj_in)
