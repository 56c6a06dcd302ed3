"""Q1 (epsilon) grasp quality: radius of the largest origin-centred ball in the convex hull of the
contact wrenches (Ferrari-Canny, L1 / sum-of-forces variant). Convention in docs/metrics.md.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial import QhullError

from .geometry import PosedHand, as_spec_and_vector, object_query, posed_hand

CONTACT_RADIUS = 0.01  # m: a link contributes a contact if its nearest point is within 1 cm
TIE_TOL = 0.0005  # m: link points this close to the link's nearest distance are averaged
MU = 1.0
N_EDGES = 8
TORQUE_SCALE = 10.0  # 1/m: torque = 10 * ((p - c) x f), the UniDexGrasp / DexGYS convention
MAX_PENETRATION_CM = 0.5  # Q1 is reported as 0 above 5 mm of penetration


def _tangents(n: np.ndarray, ref: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Tangent basis at each contact. With `ref` (K, 2, 3) (two hand-fixed directions per contact),
    t1 is the projection of the first (or, if nearly parallel to n, the second) onto the tangent
    plane, which makes the cone rotate with the scene; without it a fixed world axis is used."""
    if ref is None:
        ref = np.broadcast_to(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (len(n), 2, 3))
    t1 = np.empty_like(n)
    for k in range(len(n)):
        for r in ref[k]:
            p = r - n[k] * (r @ n[k])
            if np.linalg.norm(p) > 0.3:
                break
        t1[k] = p / np.linalg.norm(p)
    return t1, np.cross(n, t1)


def contact_wrenches(points, normals, center, *, mu: float = MU, n_edges: int = N_EDGES,
                     torque_scale: float = TORQUE_SCALE, tangent_ref=None) -> np.ndarray:
    """(K * n_edges, 6) wrenches [f, torque_scale * (p - c) x f] of the friction-cone edges.

    `normals` are OUTWARD object surface normals; the contact force pushes into the object:
    f_j = -n + mu * (cos(2 pi j / E) t1 + sin(2 pi j / E) t2) (unit normal component)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    t1, t2 = _tangents(n, None if tangent_ref is None else np.asarray(tangent_ref, dtype=np.float64))
    ang = 2 * np.pi * np.arange(n_edges) / n_edges
    f = -n[:, None] + mu * (np.cos(ang)[None, :, None] * t1[:, None] + np.sin(ang)[None, :, None] * t2[:, None])
    tau = torque_scale * np.cross((p - np.asarray(center, dtype=np.float64))[:, None], f)
    return np.concatenate([f, tau], axis=-1).reshape(-1, 6)


def q1_from_wrenches(w: np.ndarray) -> float:
    """min over facets of the hull of {w} U {0} of the facet plane's distance to the origin.
    The zero wrench is included, so an origin outside the hull of {w} becomes a hull vertex and the
    result is 0; qhull runs with 'QJ' (joggle) so degenerate (low-rank) sets still triangulate."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 6)
    if len(w) == 0:
        return 0.0
    pts = np.vstack([np.zeros((1, 6)), w])
    try:
        hull = ConvexHull(pts, qhull_options="QJ")
    except (QhullError, ValueError):
        return 0.0
    d = -hull.equations[:, -1]  # unit normals, n.x + off <= 0 inside: distance of origin = -off
    q = float(d.min())
    return q if q > 1e-9 else 0.0


def q1_from_contacts(points, normals, center, **kw) -> float:
    """Q1 of contacts (object-frame points, outward normals) about `center`; see `contact_wrenches`."""
    if len(np.asarray(points).reshape(-1, 3)) == 0:
        return 0.0
    return q1_from_wrenches(contact_wrenches(points, normals, center, **kw))


def grasp_contacts(ph: PosedHand, asset, hand_sd: np.ndarray | None = None):
    """Q1 contacts: per hand link, the object surface point nearest to the link's points (the link
    point of smallest signed distance), kept when that distance is below CONTACT_RADIUS.
    Ties are averaged: the link points within TIE_TOL of the smallest distance all count, and the
    contact is the mean of their nearest surface points (normal: their mean normal), so a flat pad on
    a flat face gives the centre of the touching patch instead of an arbitrary (rotation-dependent)
    corner. Returns (links, points, outward normals, tangent refs (K, 2, 3): the link's x and y axes)."""
    q = object_query(asset)
    sd = q.signed_distance(ph.points) if hand_sd is None else hand_sd
    links, groups = [], []
    for k, name in enumerate(ph.link_names):
        idx = np.flatnonzero(ph.link_index == k)
        if len(idx) == 0:
            continue
        m = sd[idx].min()
        if m < CONTACT_RADIUS:
            links.append(name)
            groups.append(idx[sd[idx] <= m + TIE_TOL])
    if not links:
        return [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2, 3))
    cp, cn, _ = q.closest(ph.points[np.concatenate(groups)])
    split = np.cumsum([len(g) for g in groups])[:-1]
    P = np.stack([c.mean(0) for c in np.split(cp, split)])
    N = np.stack([n.mean(0) for n in np.split(cn, split)])
    norm = np.linalg.norm(N, axis=1)
    # A link whose tied points face opposite sides of a thin part has no defined normal: drop it.
    ok = norm > 1e-6
    links = [l for l, k in zip(links, ok) if k]
    P, N = P[ok], N[ok] / norm[ok, None]
    refs = np.stack([ph.poses[l][:3, :2].T for l in links]) if links else np.zeros((0, 2, 3))
    return links, P, N, refs


def q1(spec, grasp, asset, penetration_cm: float | None = None, _posed=None, _hand_sd=None) -> float:
    """Q1 epsilon quality of `grasp` on `asset` (object frame), 0 when penetration > 5 mm."""
    if _posed is None:
        s, v = as_spec_and_vector(grasp, spec)
        _posed = posed_hand(s, v)
    if penetration_cm is None:
        from .penetration import penetration_from_posed

        penetration_cm = penetration_from_posed(_posed, asset, _hand_sd)["penetration_cm"]
    if penetration_cm > MAX_PENETRATION_CM:
        return 0.0
    _, cp, cn, refs = grasp_contacts(_posed, asset, _hand_sd)
    return q1_from_contacts(cp, cn, object_query(asset).center, tangent_ref=refs)
