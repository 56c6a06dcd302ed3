"""Pinned geometry: each library object's mesh and collision model, computed once and shipped.

The judge's verdict depends on the object's collision model, and CoACD's decomposition (and, to the
last bits, a generated mesh) differs from machine to machine. So library objects do not compute
theirs: they read `assets/geometry/<object_id>.npz` (mesh vertices, faces, part labels and the convex
hull pieces), written once by `python -m dataset_tools.pin_geometry`. `geometry_hash` names the
geometry a verdict was made with (`info["geometry"]`, and per object in every dataset).
"""
from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import trimesh

from ..cache import atomic_write_bytes
from ..paths import asset_path

INDEX = "index.json"  # {object_id: {"geometry": hash, "bytes": file size, "hulls": pieces, "faces": n}}


def geometry_dir() -> Path:
    return asset_path("geometry")


def pinned_path(object_id: str) -> Path:
    return geometry_dir() / f"{object_id}.npz"


def geometry_hash(mesh: trimesh.Trimesh, hulls: list[np.ndarray]) -> str:
    """A digest of what the physics and the observation are made of: the mesh (mass, inertia, the
    observed cloud) and the convex pieces (the collision model), at the precision they are stored."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    for piece in hulls:
        h.update(np.ascontiguousarray(piece, dtype=np.float32).tobytes())
        h.update(b"|")
    return h.hexdigest()[:16]


def pack(mesh: trimesh.Trimesh, face_parts: np.ndarray, hulls: list[np.ndarray], meta: dict) -> bytes:
    """The .npz bytes of one pinned object."""
    offsets = np.cumsum([0] + [len(p) for p in hulls]).astype(np.int64)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.asarray(mesh.vertices, dtype=np.float64),
                        faces=np.asarray(mesh.faces, dtype=np.int32), face_parts=np.asarray(face_parts, dtype=np.int32),
                        hull_vertices=np.vstack(hulls).astype(np.float32), hull_offsets=offsets,
                        meta=np.array(json.dumps(meta, sort_keys=True)))
    return buf.getvalue()


def write_pinned(object_id: str, mesh: trimesh.Trimesh, face_parts: np.ndarray, hulls: list[np.ndarray],
                 meta: dict) -> str:
    """Write one object's pinned geometry (atomically); returns its geometry hash."""
    atomic_write_bytes(pinned_path(object_id), pack(mesh, face_parts, hulls, meta))
    return geometry_hash(mesh, hulls)


def read_pinned(object_id: str) -> tuple[trimesh.Trimesh, np.ndarray, list[np.ndarray], dict] | None:
    """(mesh, face_parts, hulls, meta) of a pinned object, or None if it is not pinned."""
    path = pinned_path(object_id)
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        mesh = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
        off = z["hull_offsets"]
        hulls = [z["hull_vertices"][a:b] for a, b in zip(off[:-1], off[1:])]
        return mesh, z["face_parts"], hulls, json.loads(str(z["meta"]))


def pinned_index() -> dict[str, dict]:
    """The shipped index of pinned objects (empty before the first pin)."""
    path = geometry_dir() / INDEX
    return json.loads(path.read_text()) if path.exists() else {}
