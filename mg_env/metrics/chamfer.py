"""Chamfer distance between hand point clouds (the paper's CD, in cm)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import as_spec_and_vector, posed_hand


def chamfer_points_cm(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance (cm) between point sets `a` (N, 3) and `b` (M, 3) given in metres.

    Convention: UNSQUARED Euclidean nearest-neighbour distances,
    CD = 0.5 * (mean_{x in a} min_{y in b} |x - y| + mean_{y in b} min_{x in a} |x - y|) * 100.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("chamfer distance of an empty point set")
    dab = cKDTree(b).query(a)[0]
    dba = cKDTree(a).query(b)[0]
    return float(50.0 * (dab.mean() + dba.mean()))


def chamfer_cm(grasp_a, grasp_b, spec=None) -> float:
    """Chamfer distance (cm, convention of `chamfer_points_cm`) between the hand surface point
    clouds (2048 points, `hand_points`) of two grasps of the same hand in the same object frame.
    `grasp_a` / `grasp_b` are `Grasp`s or grasp vectors (then pass `spec`)."""
    sa, va = as_spec_and_vector(grasp_a, spec)
    sb, vb = as_spec_and_vector(grasp_b, spec or sa)
    if sa.name != sb.name:
        raise ValueError(f"chamfer_cm needs grasps of one hand, got {sa.name!r} and {sb.name!r}")
    return chamfer_points_cm(posed_hand(sa, va).points, posed_hand(sb, vb).points)
