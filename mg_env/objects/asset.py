"""The object `Asset`: one graspable object, everything the env and the metrics need about it.

An asset is a watertight triangle mesh in metres in its canonical frame (centred, upright: +z up),
a part label per face, a density, and a convex collision model. Point clouds are sampled from the
mesh with open3d and cached per (object, n, seed).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh

N_POINTS = 8192
DEFAULT_DENSITY = 500.0  # kg/m^3: DexGraspNet's object density (its Isaac Gym check,
# github.com/PKU-EPIC/DexGraspNet grasp_generation/utils/isaac_validator.py; arXiv:2210.02697)


@dataclass
class PointCloud:
    """Points on the object surface in the object frame, with outward normals and part labels."""

    points: np.ndarray  # (N, 3) float32, metres
    normals: np.ndarray  # (N, 3) float32, unit
    parts: np.ndarray  # (N,) int32, index into Asset.part_names

    @property
    def scale(self) -> float:
        """Normalisation factor: max distance of a point from the origin (paper's scale token)."""
        return float(np.linalg.norm(self.points, axis=1).max())


@dataclass
class Asset:
    object_id: str
    category: str
    mesh: trimesh.Trimesh
    face_parts: np.ndarray  # (F,) int, index into part_names
    part_names: list[str]
    density: float = DEFAULT_DENSITY
    hulls: list[np.ndarray] | None = None  # convex pieces (vertices, metres); None = convex hull of mesh
    meta: dict = field(default_factory=dict)
    # Lazily computes `hulls` from the mesh (e.g. cached CoACD) the first time `collision_hulls` is read.
    hull_loader: Callable[[trimesh.Trimesh], list[np.ndarray]] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.face_parts = np.asarray(self.face_parts, dtype=np.int32)
        if len(self.face_parts) != len(self.mesh.faces):
            raise ValueError(
                f"face_parts has {len(self.face_parts)} labels but the mesh has {len(self.mesh.faces)} faces"
            )

    # --- physical properties -------------------------------------------------------------
    @property
    def volume(self) -> float:
        return float(self.mesh.volume)

    @property
    def mass(self) -> float:
        """kg, from the mesh volume and the documented density."""
        return self.volume * self.density

    @property
    def center_mass(self) -> np.ndarray:
        return np.asarray(self.mesh.center_mass, dtype=np.float64)

    @property
    def inertia(self) -> np.ndarray:
        """3x3 inertia tensor about the centre of mass (kg m^2)."""
        return np.asarray(self.mesh.moment_inertia, dtype=np.float64) * self.density

    @property
    def collision_hulls(self) -> list[np.ndarray]:
        if self.hulls is None and self.hull_loader is not None:
            self.hulls = self.hull_loader(self.mesh)
        if self.hulls is not None:
            return self.hulls
        return [np.asarray(self.mesh.convex_hull.vertices, dtype=np.float32)]

    @property
    def geometry(self) -> str:
        """Digest of the mesh and collision model (mg_env.objects.pinned.geometry_hash): equal digests,
        equal physics input. It names the geometry in `info["geometry"]` and in datasets."""
        if "_geometry" not in self.__dict__:
            from .pinned import geometry_hash

            self.__dict__["_geometry"] = geometry_hash(self.mesh, self.collision_hulls)
        return self.__dict__["_geometry"]

    @property
    def extents(self) -> np.ndarray:
        return np.asarray(self.mesh.extents, dtype=np.float64)

    # --- sampling -------------------------------------------------------------------------
    def point_cloud(self, n: int = N_POINTS, seed: int = 0) -> PointCloud:
        key = (n, seed)
        cache = self.__dict__.setdefault("_pc_cache", {})
        if key not in cache:
            cache[key] = sample_point_cloud(self.mesh, self.face_parts, n, seed)
        return cache[key]


def sample_point_cloud(mesh: trimesh.Trimesh, face_parts: np.ndarray, n: int, seed: int) -> PointCloud:
    """Uniform area-weighted surface samples via open3d, deterministic for a given seed.

    open3d's `sample_points_uniformly` does not report which face a point came from, so the part
    label of each point is that of its nearest face (exact on the surface, up to float error).
    """
    import open3d as o3d

    o3d.utility.random.seed(int(seed))
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    m.compute_triangle_normals()
    pcd = m.sample_points_uniformly(number_of_points=int(n), use_triangle_normal=True)
    pts = np.asarray(pcd.points, dtype=np.float32)
    nrm = np.asarray(pcd.normals, dtype=np.float32)
    face_idx = nearest_faces(mesh, pts)
    return PointCloud(pts, nrm, np.asarray(face_parts, dtype=np.int32)[face_idx])


def nearest_faces(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Index of the nearest triangle for each point (open3d RaycastingScene, exact)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    res = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    return res["primitive_ids"].numpy().astype(np.int64)
