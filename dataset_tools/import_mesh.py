"""Import a real mesh into the user object library.

    python -m dataset_tools.import_mesh PATH --category mug [--parts handle body] [--units mm|cm|m]
                                        [--library DIR] [--id ID] [--density KG_M3] [--overwrite]

PATH is one of
* a mesh file (OBJ, STL, GLB/GLTF, PLY): one part ("body", or the single name given by --parts),
  unless it is a scene with several named sub-meshes (GLB/GLTF nodes, OBJ objects/groups): one part
  per sub-mesh, named after it;
* a folder with one mesh file per part (file stem = part name).
--parts selects and orders the parts (each must exist). Every part is scaled to metres, repaired
where trimesh can (merge vertices, drop degenerate/duplicate faces, fill holes, fix winding and
normals) and must then be a watertight solid; the parts are unioned (manifold3d), every face of
the union is labelled with its nearest part, and the object is centred (bounding-box centre at the
origin). Anything that cannot be fixed raises ValueError naming the file and the problem.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import trimesh

MESH_EXTS = {".obj", ".stl", ".glb", ".gltf", ".ply", ".off"}
UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0}
MIN_FACES = 4
MIN_VOLUME = 1e-9  # m^3 = 1 mm^3
SIZE_RANGE = (0.005, 2.0)  # metres, largest extent after unit conversion


def _slug(s: str) -> str:
    return re.sub(r"[^a-z0-9_]+", "_", s.lower()).strip("_") or "part"


def _scene_parts(loaded, path: Path) -> dict[str, trimesh.Trimesh]:
    """Named sub-meshes of a trimesh Scene, in world coordinates."""
    parts: dict[str, list[trimesh.Trimesh]] = {}
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        m = geom.copy()
        m.apply_transform(transform)
        name = _slug(node if node != geom_name or not geom.metadata.get("name") else geom.metadata["name"])
        parts.setdefault(name, []).append(m)
    if not parts:
        raise ValueError(f"{path}: no triangle meshes found")
    return {k: (v[0] if len(v) == 1 else trimesh.util.concatenate(v)) for k, v in parts.items()}


def read_parts(path: Path) -> dict[str, tuple[trimesh.Trimesh, Path]]:
    """{part name: (mesh in file units, source file)} from a file, a scene or a folder of part files."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_EXTS)
        if not files:
            raise ValueError(f"{path}: folder has no mesh files ({', '.join(sorted(MESH_EXTS))})")
        out = {}
        for f in files:
            m = _load_single(f)
            out[_slug(f.stem)] = (m, f)
        return out
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    if path.suffix.lower() not in MESH_EXTS:
        raise ValueError(f"{path}: unsupported format {path.suffix!r} (use {', '.join(sorted(MESH_EXTS))})")
    try:
        kw = {"group_material": False, "split_object": True} if path.suffix.lower() == ".obj" else {}
        loaded = trimesh.load(str(path), process=False, **kw)
    except Exception as e:  # noqa: BLE001 - report any loader failure with the file name
        raise ValueError(f"{path}: could not read mesh ({e})") from e
    if isinstance(loaded, trimesh.Scene):
        if len(loaded.geometry) == 1:
            return {"body": (loaded.dump(concatenate=True), path)}
        return {k: (m, path) for k, m in _scene_parts(loaded, path).items()}
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{path}: contains no triangle mesh (got {type(loaded).__name__})")
    return {"body": (loaded, path)}


def _load_single(f: Path) -> trimesh.Trimesh:
    try:
        m = trimesh.load(str(f), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{f}: could not read mesh ({e})") from e
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"{f}: contains no triangles")
    return m


def repair(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    """Make `mesh` a watertight, outward-oriented solid, or raise ValueError naming `what`."""
    if len(mesh.faces) < MIN_FACES:
        raise ValueError(f"{what}: degenerate mesh, only {len(mesh.faces)} faces (a closed solid needs >= {MIN_FACES})")
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=True)
    m.merge_vertices()
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
    trimesh.repair.fix_winding(m)
    trimesh.repair.fix_inversion(m, multibody=True)
    trimesh.repair.fix_normals(m, multibody=True)
    if not m.is_watertight:
        open_edges = int(len(trimesh.grouping.group_rows(m.edges_sorted, require_count=1)))
        raise ValueError(f"{what}: not watertight and could not be repaired ({open_edges} open edges remain)")
    if len(m.faces) < MIN_FACES or abs(m.volume) < MIN_VOLUME:
        raise ValueError(f"{what}: degenerate mesh (volume {abs(m.volume):.3g} m^3, {len(m.faces)} faces): "
                         "flat or empty, not a solid")
    if m.volume < 0:
        m.invert()
    return m


def import_mesh(path, category: str, parts: list[str] | None = None, units: str = "m",
                library: str | Path | None = None, object_id: str | None = None,
                density: float | None = None, overwrite: bool = False) -> str:
    """Import `path` into the library; returns the new object id."""
    from mg_env.objects import CATEGORIES, PRIMITIVES
    from mg_env.objects.asset import DEFAULT_DENSITY
    from mg_env.objects.library import library_root, write_library_object
    from mg_env.objects.procedural import assemble

    path = Path(path)
    if units not in UNITS:
        raise ValueError(f"units must be one of {sorted(UNITS)}, got {units!r}")
    category = _slug(category)
    raw = read_parts(path)
    if parts:
        want = [_slug(p) for p in parts]
        if len(raw) == 1 and len(want) == 1:
            raw = {want[0]: next(iter(raw.values()))}
        missing = [p for p in want if p not in raw]
        if missing:
            raise ValueError(f"{path}: parts {missing} not found; the file/folder has parts {sorted(raw)}")
        raw = {p: raw[p] for p in want}
    scale = UNITS[units]
    meshes = {}
    for name, (m, src) in raw.items():
        m = m.copy()
        m.apply_scale(scale)
        meshes[name] = repair(m, f"{src} (part {name!r})")
    names = list(meshes)
    mesh, labels = assemble(meshes, names, what=str(path))
    size = float(mesh.extents.max())
    if not SIZE_RANGE[0] <= size <= SIZE_RANGE[1]:
        raise ValueError(f"{path}: object is {size:.4g} m across after --units {units}; "
                         f"expected {SIZE_RANGE[0]}-{SIZE_RANGE[1]} m (wrong --units?)")
    oid = _slug(object_id) if object_id else f"{category}_{_slug(path.stem)}"
    root = Path(library) if library is not None else library_root()
    builtin = oid in PRIMITIVES or (oid.rpartition("_")[0] in CATEGORIES and oid.rpartition("_")[2].isdigit())
    if builtin:
        raise ValueError(f"id {oid!r} is reserved for a built-in object; pass --id")
    if (root / oid / "meta.json").exists() and not overwrite:
        raise ValueError(f"{root / oid} already exists (use --overwrite or another --id)")
    if density is None:
        density = CATEGORIES[category].density if category in CATEGORIES else DEFAULT_DENSITY
    meta = {
        "object_id": oid, "category": category, "part_names": names, "density": float(density),
        "source": "imported", "source_path": str(path.resolve()), "units": units,
        "n_faces": int(len(mesh.faces)), "volume_m3": float(mesh.volume),
        "extents_m": [float(x) for x in mesh.extents],
    }
    write_library_object(root, oid, mesh, labels, meta)
    return oid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dataset_tools.import_mesh", description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="mesh file (OBJ/STL/GLB/GLTF/PLY) or folder with one file per part")
    ap.add_argument("--category", required=True)
    ap.add_argument("--parts", nargs="+", default=None, help="part names to import, in label order")
    ap.add_argument("--units", default="m", choices=sorted(UNITS))
    ap.add_argument("--library", default=None, help="library folder (default $MG_ENV_LIBRARY or the cache)")
    ap.add_argument("--id", dest="object_id", default=None)
    ap.add_argument("--density", type=float, default=None, help="kg/m^3 (default: the category's)")
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    try:
        oid = import_mesh(a.path, a.category, a.parts, a.units, a.library, a.object_id, a.density, a.overwrite)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(oid)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
