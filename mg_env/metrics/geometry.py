"""Shared geometry for the metrics: grasp -> posed hand points (numpy), per-asset open3d queries,
and the analytic signed distance of the hand's collision geoms.

Units inside this module are metres; the public metrics convert to cm.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..hands import HandSpec, get_hand
from ..hands.surface import hand_points

# Inside/outside votes: three generic (not axis-aligned, not coplanar) unit ray directions.
_RAY_DIRECTIONS = np.array([[0.5377, 0.8150, 0.2160], [-0.6283, 0.3138, 0.7118], [0.2462, -0.6918, 0.6789]],
                           dtype=np.float32)
_RAY_DIRECTIONS /= np.linalg.norm(_RAY_DIRECTIONS, axis=1, keepdims=True)

# Object points used to measure how deep the object enters the hand (Asset.point_cloud(n)).
N_OBJECT_POINTS = 8192


# --- grasps ------------------------------------------------------------------------------------
def as_spec_and_vector(grasp, spec: HandSpec | str | None = None) -> tuple[HandSpec, np.ndarray]:
    """Accept a `Grasp` (its hand is used) or a grasp vector (then `spec` is required)."""
    from ..grasp import Grasp

    if isinstance(grasp, Grasp):
        s = get_hand(grasp.hand)
        if spec is not None and get_hand(spec).name != s.name:
            raise ValueError(f"grasp is for hand {s.name!r}, not {get_hand(spec).name!r}")
        return s, grasp.to_vector().astype(np.float64)
    if spec is None:
        raise ValueError("a grasp vector needs its hand: pass spec=")
    s = get_hand(spec)
    v = np.asarray(grasp, dtype=np.float64).reshape(-1)
    if v.shape[0] != s.grasp_dim:
        raise ValueError(f"grasp vector for {s.name!r} must have {s.grasp_dim} values, got {v.shape[0]}")
    return s, v


def link_poses(spec: HandSpec, v: np.ndarray) -> dict[str, np.ndarray]:
    """Object-frame 4x4 pose of every link for grasp vector `v` (numpy reference FK)."""
    from ..grasp import Grasp

    return spec.link_poses(Grasp.from_vector(spec, v).to_matrix(), v[6:])


@dataclass
class PosedHand:
    """The hand's surface points posed for one grasp (object frame, metres)."""

    spec: HandSpec
    poses: dict[str, np.ndarray]
    points: np.ndarray  # (N, 3)
    link_index: np.ndarray  # (N,) index into link_names
    link_names: tuple[str, ...]


def posed_hand(spec: HandSpec, v: np.ndarray) -> PosedHand:
    hp = hand_points(spec)
    poses = link_poses(spec, v)
    return PosedHand(spec, poses, hp.posed(poses), hp.link_index, hp.link_names)


# --- the object ----------------------------------------------------------------------------------
class ObjectQuery:
    """open3d RaycastingScene of an asset's mesh (built once per asset, see `object_query`)."""

    def __init__(self, asset):
        import open3d as o3d

        self._o3c = o3d.core
        mesh = asset.mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )
        self.face_parts = np.asarray(asset.face_parts, dtype=np.int64)
        self.part_names = list(asset.part_names)
        self.category = asset.category
        self.center = np.asarray(asset.center_mass, dtype=np.float64)
        pc = asset.point_cloud(N_OBJECT_POINTS)
        self.points = np.asarray(pc.points, dtype=np.float64)

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """(N,) metres, negative inside (mesh must be watertight).

        open3d's own `compute_signed_distance` decides inside/outside from the parity of ONE ray,
        which is wrong when that ray grazes an edge or a vertex (seen here: a point 4.9 cm below a
        frying pan reported 4.9 cm inside). The sign here is a majority vote of three rays in
        fixed, generic directions; the distance is open3d's exact unsigned distance.
        """
        if len(pts) == 0:
            return np.zeros(0)
        p = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 3)
        dist = self.scene.compute_distance(self._o3c.Tensor(p)).numpy().astype(np.float64)
        votes = np.zeros(len(p), dtype=np.int64)
        for d in _RAY_DIRECTIONS:
            rays = np.concatenate([p, np.broadcast_to(d, p.shape)], axis=1).astype(np.float32)
            votes += self.scene.count_intersections(self._o3c.Tensor(rays)).numpy().astype(np.int64) % 2
        return np.where(votes >= 2, -dist, dist)

    def closest(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closest surface points, outward face normals, face ids) for each point."""
        if len(pts) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        t = self._o3c.Tensor(np.ascontiguousarray(pts, dtype=np.float32))
        r = self.scene.compute_closest_points(t)
        return (r["points"].numpy().astype(np.float64), r["primitive_normals"].numpy().astype(np.float64),
                r["primitive_ids"].numpy().astype(np.int64))


def object_query(asset) -> ObjectQuery:
    """The cached `ObjectQuery` of `asset` (stored on the asset object itself)."""
    q = asset.__dict__.get("_mg_metrics_query")
    if q is None or q[0] is not asset.mesh:
        q = (asset.mesh, ObjectQuery(asset))
        asset.__dict__["_mg_metrics_query"] = q
    return q[1]


# --- the hand's volume ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _HandGeom:
    link: str
    type: str
    pose: np.ndarray  # 4x4 in the link frame
    size: np.ndarray
    planes: np.ndarray | None = None  # mesh: (F, 4) unit normal n and offset d, inside: n.x <= d
    radius: float = np.inf  # bounding radius about the geom origin
    box: np.ndarray | None = None  # mesh: (2, 3) bounds of the hull in the geom frame


def hull_planes(hull) -> np.ndarray:
    """(F, 4) face planes of a convex trimesh: unit normal n and offset d, inside where n.x <= d (the
    triangles of one face share a plane: kept once)."""
    n = np.asarray(hull.face_normals)
    d = np.einsum("ij,ij->i", n, hull.vertices[hull.faces[:, 0]])
    return np.unique(np.round(np.c_[n, d], 9), axis=0)


@lru_cache(maxsize=None)
def hand_geoms(spec: HandSpec) -> tuple[_HandGeom, ...]:
    import trimesh

    out = []
    for name, link in spec.tree.links.items():
        for g in link.geoms:
            planes, size = None, np.asarray(g.size, dtype=np.float64)
            radius = {"box": lambda: np.linalg.norm(size), "sphere": lambda: size[0],
                      "capsule": lambda: size[0] + size[1], "cylinder": lambda: np.hypot(size[0], size[1]),
                      "mesh": lambda: np.linalg.norm(g.mesh_vertices, axis=1).max()}[g.type]()
            if g.type == "mesh":
                hull = trimesh.Trimesh(g.mesh_vertices, process=False).convex_hull
                planes = hull_planes(hull)
                box = np.asarray(hull.bounds, dtype=np.float64)
            else:
                box = None
            out.append(_HandGeom(name, g.type, np.asarray(g.pose), size, planes, float(radius), box))
    return tuple(out)


def geom_signed_distance(g: _HandGeom, x: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points `x` (geom frame) to one geom; exact inside every type
    (outside it is exact for box / sphere / capsule / cylinder, a lower bound for meshes)."""
    if g.type == "box":
        q = np.abs(x) - g.size
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    if g.type == "sphere":
        return np.linalg.norm(x, axis=1) - g.size[0]
    if g.type == "capsule":
        r, h = g.size[:2]
        z = np.clip(x[:, 2], -h, h)
        return np.linalg.norm(x - np.c_[np.zeros((len(x), 2)), z], axis=1) - r
    if g.type == "cylinder":
        r, h = g.size[:2]
        d = np.c_[np.linalg.norm(x[:, :2], axis=1) - r, np.abs(x[:, 2]) - h]
        return np.minimum(d.max(1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)
    if g.type == "mesh":
        out = np.full(len(x), np.inf)
        lo, hi = g.box
        m = np.flatnonzero(np.all((x >= lo) & (x <= hi), axis=1))  # outside the bounds: sd > 0
        out[m] = (x[m] @ g.planes[:, :3].T - g.planes[:, 3]).max(1)
        out[np.isinf(out)] = np.maximum(lo - x[np.isinf(out)], x[np.isinf(out)] - hi).max(1)
        return out
    raise ValueError(f"unknown geom type {g.type!r}")


def hand_signed_distance(spec: HandSpec, poses: dict[str, np.ndarray], pts: np.ndarray,
                         inside_only: bool = False) -> np.ndarray:
    """(N,) signed distance (m) of object-frame points to the union of the hand's collision geoms
    (min over geoms; negative inside). With `inside_only`, each geom is evaluated only for points
    within its bounding sphere (the others get +inf): right for every negative value, much faster."""
    sd = np.full(len(pts), np.inf)
    geoms = hand_geoms(spec)
    frames = [poses[g.link] @ g.pose for g in geoms]
    if inside_only:
        # only points in the box around all bounding spheres can be inside a geom (usually a few
        # percent of an object's cloud): the same values, without testing every point on every geom
        lo = np.min([T[:3, 3] - g.radius for g, T in zip(geoms, frames)], axis=0)
        hi = np.max([T[:3, 3] + g.radius for g, T in zip(geoms, frames)], axis=0)
        near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        sub, sub_sd = pts[near], sd[near]
        for g, T in zip(geoms, frames):
            d = sub - T[:3, 3]
            m = np.flatnonzero(np.einsum("ij,ij->i", d, d) < g.radius ** 2)
            if len(m):
                sub_sd[m] = np.minimum(sub_sd[m], geom_signed_distance(g, d[m] @ T[:3, :3]))
        sd[near] = sub_sd
        return sd
    for g, T in zip(geoms, frames):
        sd = np.minimum(sd, geom_signed_distance(g, (pts - T[:3, 3]) @ T[:3, :3]))
    return sd
