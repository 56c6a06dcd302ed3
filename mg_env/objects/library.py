"""The user object library: imported real meshes, one folder per object.

Layout of `library_root()` (`$MG_ENV_LIBRARY`, default `cache_dir("library")`):

    <object_id>/mesh.ply         watertight mesh, metres, canonical frame (binary PLY)
    <object_id>/face_parts.npy   (F,) int32 part index per face, same face order as mesh.ply
    <object_id>/meta.json        object_id, category, part_names, density, source, ...

`meta.json` is written last, so a folder without it (an interrupted import) is ignored.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import trimesh

from ..cache import atomic_write_bytes, cache_dir


def library_root() -> Path:
    env = os.environ.get("MG_ENV_LIBRARY")
    if env:
        p = Path(env)
        p.mkdir(parents=True, exist_ok=True)
        return p
    return cache_dir("library")


def library_metas(root: Path | None = None) -> dict[str, dict]:
    """{object_id: meta} of every complete object in the library (reads only the small JSON files)."""
    root = library_root() if root is None else Path(root)
    out = {}
    try:
        entries = list(os.scandir(root))
    except FileNotFoundError:
        return out
    for e in entries:
        mp = os.path.join(e.path, "meta.json")
        if e.is_dir() and os.path.exists(mp):
            try:
                with open(mp) as f:
                    meta = json.load(f)
                out[meta.get("object_id", e.name)] = meta | {"_dir": e.path}
            except (OSError, ValueError):
                continue
    return out


def write_library_object(root: Path, object_id: str, mesh: trimesh.Trimesh, face_parts: np.ndarray,
                         meta: dict) -> Path:
    d = Path(root) / object_id
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(d / "mesh.ply", trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    buf = io.BytesIO()
    np.save(buf, np.asarray(face_parts, dtype=np.int32))
    atomic_write_bytes(d / "face_parts.npy", buf.getvalue())
    atomic_write_bytes(d / "meta.json", json.dumps(meta, indent=2, sort_keys=True).encode())
    return d


def read_library_object(meta: dict) -> tuple[trimesh.Trimesh, np.ndarray]:
    d = Path(meta["_dir"])
    with open(d / "mesh.ply", "rb") as f:
        raw = trimesh.exchange.ply.load_ply(f)
    mesh = trimesh.Trimesh(raw["vertices"], raw["faces"], process=False)
    face_parts = np.load(d / "face_parts.npy")
    return mesh, face_parts
