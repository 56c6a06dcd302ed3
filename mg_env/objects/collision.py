"""Convex collision models from CoACD, cached on disk.

`coacd_hulls(mesh)` runs CoACD through its Python API (`coacd.Mesh` / `coacd.run_coacd`) with the
FAST parameters below and stores the hull vertices in `cache_dir("coacd")`, keyed by a hash of
the mesh vertices/faces, the parameters and the coacd version, written atomically. A second call
for the same mesh (in any process) reads the file instead of decomposing again.
"""
from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import trimesh

from ..cache import atomic_write_bytes, cache_dir

# Fast settings: ~3-4 s for a 2k-face mug on one core, still follows handles and cavities.
COACD_PARAMS = dict(
    threshold=0.2,  # concavity tolerance (CoACD default 0.05; higher = fewer, coarser pieces)
    preprocess_mode="auto",
    preprocess_resolution=30,  # manifold pre-processing voxel resolution (default 50)
    resolution=1000,  # surface samples for the concavity metric (default 2000)
    mcts_nodes=10,  # MCTS search width (default 20)
    mcts_iterations=50,  # MCTS iterations (default 150)
    mcts_max_depth=2,  # MCTS depth (default 3)
    max_convex_hull=-1,
    seed=0,
)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("coacd")
    except Exception:
        return "unknown"


def hull_cache_path(mesh: trimesh.Trimesh, params: dict | None = None) -> Path:
    params = dict(COACD_PARAMS if params is None else params)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    h.update(_version().encode())
    return cache_dir("coacd") / f"{h.hexdigest()[:24]}.npz"


def load_cached_hulls(path: Path) -> list[np.ndarray] | None:
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            verts, offsets = z["vertices"], z["offsets"]
        return [verts[a:b].astype(np.float32) for a, b in zip(offsets[:-1], offsets[1:])]
    except Exception:  # corrupt / foreign file: decompose again
        return None


class CoacdError(RuntimeError):
    """CoACD could not decompose a mesh (it aborted, or returned no piece) with any of its settings."""


def run_coacd(mesh: trimesh.Trimesh, params: dict | None = None, convex_fallback: bool = False) -> list[np.ndarray]:
    """Decompose now (no cache): list of hull vertex arrays, float32 metres.

    CoACD runs in a child process (`_coacd_worker`) because it can abort on a C++ assertion for
    some inputs. If it fails with the given params it is retried with preprocess_mode="on" (manifold
    remeshing first). If both fail, the error says so: a convex hull in its place would silently
    change what the judge tests (a mug without its cavity), so it is only used where asked for
    (`convex_fallback=True`, and then recorded by the caller).
    """
    import subprocess
    import sys
    import tempfile

    params = dict(COACD_PARAMS if params is None else params)
    attempts = [params] + ([dict(params, preprocess_mode="on")] if params.get("preprocess_mode") != "on" else [])
    with tempfile.TemporaryDirectory(prefix="mg_coacd_") as d:
        src, dst = Path(d) / "in.npz", Path(d) / "out.npz"
        np.savez(src, vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=np.asarray(mesh.faces, dtype=np.int32))
        why = []
        for p in attempts:
            r = subprocess.run([sys.executable, "-m", "mg_env.objects._coacd_worker", str(src), str(dst), json.dumps(p)],
                               capture_output=True, text=True)
            if r.returncode == 0 and dst.exists():
                hulls = load_cached_hulls(dst)
                if hulls:
                    return hulls
            tail = (r.stderr.strip().splitlines() or ["no piece returned"])[-1][:200]
            why.append(f"preprocess_mode={p.get('preprocess_mode')}: exit {r.returncode}, {tail}")
    if convex_fallback:
        return [np.asarray(mesh.convex_hull.vertices, dtype=np.float32)]
    raise CoacdError(f"CoACD failed on a mesh of {len(mesh.faces)} faces ({'; '.join(why)}); its convex hull would "
                     "change the object the judge tests, so it is not used silently")


def coacd_hulls(mesh: trimesh.Trimesh, params: dict | None = None) -> list[np.ndarray]:
    """Hull vertices from the disk cache, or from CoACD (then cached)."""
    path = hull_cache_path(mesh, params)
    hulls = load_cached_hulls(path)
    if hulls is not None:
        return hulls
    hulls = run_coacd(mesh, params)
    save_hulls(path, hulls)
    return hulls


def save_hulls(path: Path, hulls: list[np.ndarray]) -> None:
    """Hull vertices as one .npz (vertices + offsets), written atomically; read by `load_cached_hulls`."""
    offsets = np.cumsum([0] + [len(h) for h in hulls]).astype(np.int64)
    buf = io.BytesIO()
    np.savez(buf, vertices=np.vstack(hulls).astype(np.float32), offsets=offsets)
    atomic_write_bytes(path, buf.getvalue())
