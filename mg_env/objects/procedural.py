"""Turn a category declaration into a watertight, part-labelled mesh, with an on-disk cache.

Pipeline: sample parameters -> build each part (watertight) -> union the parts with manifold3d
(through trimesh's boolean interface) -> label every face of the union by the part whose surface
is nearest to the face centroid -> centre (bounding-box centre at the origin) -> validate.
Generated meshes are cached in `cache_dir("objects")` keyed by the id and a hash of the generator
source, so editing a category invalidates its cache automatically.
"""
from __future__ import annotations

import hashlib
import io
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh

from ..cache import atomic_write_bytes, cache_dir
from .categories import CATEGORIES, sample_params


@lru_cache(maxsize=1)
def generator_key() -> str:
    """Hash of the generator source (parts, categories, this file): part of every cache key."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in ("parts.py", "categories.py", "procedural.py"):
        h.update((here / name).read_bytes())
    h.update(trimesh.__version__.encode())
    return h.hexdigest()[:16]


def union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    if len(meshes) == 1:
        return meshes[0]
    # manifold's output is watertight as is; re-processing (vertex merging) can break that
    return trimesh.boolean.union(meshes, engine="manifold")


def label_faces(mesh: trimesh.Trimesh, parts: list[trimesh.Trimesh]) -> np.ndarray:
    """Part index of every face of `mesh`: the part whose surface is nearest to the face centroid."""
    import open3d as o3d

    q = o3d.core.Tensor(np.asarray(mesh.triangles_center, dtype=np.float32))
    dist = np.empty((len(parts), len(mesh.faces)), dtype=np.float32)
    for i, part in enumerate(parts):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(part.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(part.faces, dtype=np.uint32)))
        dist[i] = scene.compute_distance(q).numpy()
    return dist.argmin(axis=0).astype(np.int32)


def assemble(part_meshes: dict[str, list[trimesh.Trimesh] | trimesh.Trimesh], part_names: list[str],
             what: str = "object") -> tuple[trimesh.Trimesh, np.ndarray]:
    """Union the parts into one watertight mesh and label its faces; centre it; validate."""
    solids = []
    for name in part_names:
        m = part_meshes[name]
        solids.append(union(list(m)) if isinstance(m, (list, tuple)) else m)
    mesh = union(solids)
    if not mesh.is_watertight or mesh.volume <= 0:
        raise ValueError(f"{what}: union of parts {part_names} is not a watertight solid")
    labels = label_faces(mesh, solids)
    missing = [part_names[i] for i in range(len(part_names)) if not np.any(labels == i)]
    if missing:
        raise ValueError(f"{what}: parts {missing} are hidden inside the others (no faces on the surface)")
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    return mesh, labels


def generate(category: str, index: int) -> tuple[trimesh.Trimesh, np.ndarray, dict]:
    """Build instance `index` of `category` from scratch: (mesh, face_parts, params)."""
    cat = CATEGORIES[category]
    params = sample_params(cat, index)
    mesh, labels = assemble(cat.build(params), list(cat.parts), what=f"{category}_{index:03d}")
    return mesh, labels, params


def cached_generate(category: str, index: int) -> tuple[trimesh.Trimesh, np.ndarray, dict]:
    """`generate`, through the on-disk mesh cache."""
    path = cache_dir("objects") / f"{category}_{index:03d}-{generator_key()}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                mesh = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
                labels = z["face_parts"]
            return mesh, labels, sample_params(CATEGORIES[category], index)
        except Exception:  # a corrupt cache file is just regenerated
            pass
    mesh, labels, params = generate(category, index)
    buf = io.BytesIO()
    np.savez(buf, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces, dtype=np.int32),
             face_parts=labels)
    atomic_write_bytes(path, buf.getvalue())
    return mesh, labels, params
