"""Points on a hand's collision surface, per link, in link frames: the hand's point cloud.

Used for pictures, contact annotation, Chamfer distance and penetration. The set is fixed and
deterministic: `N_HAND_POINTS` points in total, spread over the links in proportion to their
collision surface area (at least `MIN_PER_LINK` per link that has geometry), sampled with a fixed
seed. Pose them with forward kinematics (`KinematicTree.link_poses` or the torch version).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import trimesh

from .kinematics import Geom
from .spec import HandSpec

N_HAND_POINTS = 2048
MIN_PER_LINK = 16
SEED = 0


def geom_mesh(g: Geom) -> trimesh.Trimesh:
    """A triangle mesh of a collision geom, in its link frame."""
    if g.type == "box":
        m = trimesh.creation.box(extents=2 * g.size)
    elif g.type == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=float(g.size[0]))
    elif g.type == "capsule":
        m = trimesh.creation.capsule(height=2 * float(g.size[1]), radius=float(g.size[0]), count=[12, 12])
    elif g.type == "cylinder":
        m = trimesh.creation.cylinder(radius=float(g.size[0]), height=2 * float(g.size[1]), sections=16)
    elif g.type == "mesh":
        m = trimesh.Trimesh(g.mesh_vertices, process=False).convex_hull  # PhysX uses the convex hull
    else:
        raise ValueError(f"unknown geom type {g.type!r}")
    m.apply_transform(g.pose)
    return m


@dataclass(frozen=True)
class HandPoints:
    """`points[i]` lies on link `link_names[link_index[i]]`, in that link's frame."""

    link_names: tuple[str, ...]
    link_index: np.ndarray  # (N,) int
    points: np.ndarray  # (N, 3) float64, link frame
    normals: np.ndarray  # (N, 3) outward normals, link frame

    def posed(self, link_poses: dict[str, np.ndarray]) -> np.ndarray:
        """World (or object-frame) points given 4x4 link poses."""
        out = np.empty_like(self.points)
        for name, rows, pts in self._by_link:
            T = link_poses[name]
            out[rows] = pts @ T[:3, :3].T + T[:3, 3]
        return out

    @cached_property
    def _by_link(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(link, its rows, its points) once: `posed` runs per candidate grasp in the agents' checks."""
        out = []
        for k, name in enumerate(self.link_names):
            rows = np.flatnonzero(self.link_index == k)
            out.append((name, rows, self.points[rows]))
        return out


@lru_cache(maxsize=None)
def hand_points(spec: HandSpec, n: int = N_HAND_POINTS) -> HandPoints:
    meshes = {}
    for name, link in spec.tree.links.items():
        if link.geoms:
            meshes[name] = trimesh.util.concatenate([geom_mesh(g) for g in link.geoms])
    names = tuple(meshes)
    areas = np.array([meshes[k].area for k in names])
    counts = np.maximum(MIN_PER_LINK, np.floor(areas / areas.sum() * n)).astype(int)
    while counts.sum() > n:  # take the excess from the largest links
        counts[np.argmax(counts)] -= 1
    counts[np.argmax(areas)] += n - counts.sum()
    pts, nrm, idx = [], [], []
    for k, (name, c) in enumerate(zip(names, counts)):
        p, f = trimesh.sample.sample_surface(meshes[name], int(c), seed=SEED + k)
        pts.append(p)
        nrm.append(meshes[name].face_normals[f])
        idx.append(np.full(int(c), k))
    return HandPoints(names, np.concatenate(idx), np.concatenate(pts), np.concatenate(nrm))
