"""The user object library: imported real meshes, one folder per object.

Layout of `library_root()` (`$MG_ENV_LIBRARY`, default `cache_dir("library")`):

    <object_id>/mesh.ply         watertight mesh, metres, canonical frame (binary PLY)
    <object_id>/face_parts.npy   (F,) int32 part index per face, same face order as mesh.ply
    <object_id>/meta.json        object_id, category, part_names, density, source, ...

An entry is written complete into a hidden folder beside it (`.<object_id>.<pid>.<random>.tmp`) and then
swapped in with one rename (Linux `renameat2(RENAME_EXCHANGE)`; elsewhere two renames, between which
the entry is briefly absent, never half-written). Hidden folders are never listed, and leftovers of
a killed import (its pid no longer runs) are removed by the next import of that id. A folder without meta.json is ignored.
"""
from __future__ import annotations

import ctypes
import io
import json
import os
import shutil
import tempfile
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
        if not e.name.startswith(".") and e.is_dir() and os.path.exists(mp):
            try:
                with open(mp) as f:
                    meta = json.load(f)
                out[meta.get("object_id", e.name)] = meta | {"_dir": e.path}
            except (OSError, ValueError):
                continue
    return out


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic rename (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def write_library_object(root: Path, object_id: str, mesh: trimesh.Trimesh, face_parts: np.ndarray,
                         meta: dict, hulls: list[np.ndarray] | None = None) -> Path:
    """Write the entry beside the old one and swap it in; replaces an existing entry (the caller decides
    whether that is allowed). `hulls`: the object's collision model when the source gives one (written
    with the entry, so it is never computed here); None: CoACD on first use. Returns the entry folder."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(f".{object_id}.*.tmp"):  # left by an import that was killed (not a live one's)
        if not _pid_alive(stale.name[len(object_id) + 2:].partition(".")[0]):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{object_id}.{os.getpid()}.", suffix=".tmp"))
    final = root / object_id
    try:
        atomic_write_bytes(tmp / "mesh.ply", trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
        buf = io.BytesIO()
        np.save(buf, np.asarray(face_parts, dtype=np.int32))
        atomic_write_bytes(tmp / "face_parts.npy", buf.getvalue())
        if hulls is not None:
            from . import HULLS_FILE
            from .collision import save_hulls

            save_hulls(tmp / HULLS_FILE, hulls)
        atomic_write_bytes(tmp / "meta.json", json.dumps(meta, indent=2, sort_keys=True).encode())
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700 folders; a library is meant to be shared
        if not final.exists():
            os.rename(tmp, final)
        elif not _exchange(tmp, final):
            old = root / f".{object_id}.{os.getpid()}.old.tmp"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # after a swap: the old entry; after a failure: the new one
    return final


def _pid_alive(pid: str) -> bool:
    """Whether the temp folder's writer (its pid, in the name) still runs; a name without one is stale."""
    if not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def read_library_object(meta: dict) -> tuple[trimesh.Trimesh, np.ndarray]:
    d = Path(meta["_dir"])
    with open(d / "mesh.ply", "rb") as f:
        raw = trimesh.exchange.ply.load_ply(f)
    mesh = trimesh.Trimesh(raw["vertices"], raw["faces"], process=False)
    face_parts = np.load(d / "face_parts.npy")
    return mesh, face_parts
