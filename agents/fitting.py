"""Point-cloud checks of a proposed grasp, for agents that pick or fix their proposals with the
observation only (never the mesh, never the physics): back a hand off until it clears the cloud,
and rank candidates by how well they sit on it. Used by retrieval (transfers) and cvae (samples)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from mg_env.grasp import Grasp
from mg_env.hands.surface import hand_points
from mg_env.metrics import points_in_hand_depth_cm

BACKOFF_STEP = 0.005  # m: finer than the fingers' ~2 cm thickness, coarse enough for a few checks
BACKOFF_MAX = 0.03  # m: beyond 3 cm the fingers no longer reach the surface the proposal touched
BACKOFF_TOL = 0.2  # cm: the env forgives small initial penetration; 2 mm leaves margin below its limit
# fit_cost = mean finger gap (cm) + PEN_WEIGHT x penetration beyond BACKOFF_TOL (cm). 10: the env
# fails a grasp for initial penetration, while closing the fingers can make up a gap; 1 mm too deep
# weighs like 1 cm of gap.
PEN_WEIGHT = 10.0


def depth_cm(grasp: Grasp, points: np.ndarray) -> float:
    """Deepest observed object point inside the hand's collision geoms (cm)."""
    spec = grasp.spec
    return points_in_hand_depth_cm(spec, spec.link_poses(grasp.to_matrix(), grasp.joints), points)


def back_off(grasp: Grasp, points: np.ndarray) -> Grasp:
    """The grasp moved back along its approach axis in BACKOFF_STEP steps until no observed point
    lies deeper than BACKOFF_TOL inside the hand; unchanged when even BACKOFF_MAX does not clear."""
    spec = grasp.spec
    a = grasp.to_matrix()[:3, :3] @ np.asarray(spec.approach)
    for k in range(int(round(BACKOFF_MAX / BACKOFF_STEP)) + 1):
        g = Grasp(spec.name, grasp.position - a * BACKOFF_STEP * k, grasp.rotation, grasp.joints)
        if depth_cm(g, points) <= BACKOFF_TOL:
            return g
    return grasp


def fit_cost(grasp: Grasp, points: np.ndarray, tree: cKDTree | None = None) -> float:
    """How well a grasp sits on an observed cloud: mean over fingers of the finger's smallest
    distance to the cloud (cm) + PEN_WEIGHT * penetration beyond BACKOFF_TOL (cm). Lower is better."""
    spec = grasp.spec
    tree = tree or cKDTree(np.asarray(points, np.float64))
    poses = spec.link_poses(grasp.to_matrix(), grasp.joints)
    gaps = [100.0 * d for _, _, d in filter(None, finger_gaps(spec, poses, tree))]
    depth = points_in_hand_depth_cm(spec, poses, points)
    return float(np.mean(gaps) + PEN_WEIGHT * max(0.0, depth - BACKOFF_TOL))


def finger_gaps(spec, poses: dict[str, np.ndarray], tree: cKDTree) -> list[tuple[np.ndarray, int, float] | None]:
    """Per finger of `spec.fingers`, in order: (its surface point nearest the cloud, the index of the
    cloud point nearest it, their distance in m); None for a finger without surface points."""
    hp = hand_points(spec)
    rows, owner = _finger_rows(spec)
    if len(rows) == 0:
        return [None] * len(spec.fingers)
    surface = hp.posed(poses)[rows]  # only the fingers' points are queried (the palm's are not needed)
    dist, idx = tree.query(surface)
    out = []
    for k in range(len(spec.fingers)):
        mine = np.flatnonzero(owner == k)
        if len(mine) == 0:
            out.append(None)
            continue
        j = mine[np.argmin(dist[mine])]
        out.append((surface[j], int(idx[j]), float(dist[j])))
    return out


@lru_cache(maxsize=None)
def _finger_rows(spec) -> tuple[np.ndarray, np.ndarray]:
    """The rows of hand_points(spec) on a finger, and which finger (index into spec.fingers) owns each:
    computed once per hand (matching link names per call cost ~5 ms, a third of a refiner episode's
    overhead outside env.step)."""
    hp = hand_points(spec)
    names = np.asarray(hp.link_names)[hp.link_index]
    owner = np.full(len(names), -1)
    for k, links in enumerate(spec.fingers.values()):
        owner[np.isin(names, links) & (owner < 0)] = k
    rows = np.flatnonzero(owner >= 0)
    return rows, owner[rows]


def best_fit(grasps: list[Grasp], points: np.ndarray) -> Grasp:
    """The grasp of lowest fit_cost (the first of equals: callers pass their preferred order)."""
    if len(grasps) == 1:
        return grasps[0]
    tree = cKDTree(np.asarray(points, np.float64))
    return grasps[int(np.argmin([fit_cost(g, points, tree) for g in grasps]))]
