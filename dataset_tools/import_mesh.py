"""Import a real mesh into the user object library.

    python -m dataset_tools.import_mesh PATH --category mug [--parts handle body] [--units mm|cm|m]
        [--scale S | --target-size M] [--up auto|x|y|z|-x|-y|-z] [--density KG_M3 | --mass KG]
        [--allow-pieces] [--library DIR] [--id ID] [--overwrite]

PATH is one of
* a mesh file (OBJ, STL, GLB/GLTF, PLY, OFF): one part ("body", or the single name given by --parts),
  unless it is a scene with several named sub-meshes (GLB/GLTF nodes, OBJ objects/groups): one part
  per sub-mesh, named after it;
* a folder with one mesh file per part (file stem = part name).

Every part is checked (no NaN/inf vertex), brought to metres and to +z up (--units, --scale, --up),
repaired where that is safe (merge vertices, drop degenerate/duplicate faces, fill holes: small ones
with trimesh, larger planar ones with a fan, fix winding and normals) and must then be a watertight
solid; overlapping shells inside a part are unioned (their volume would otherwise count twice). The
parts are unioned (manifold3d), every face of the union is labelled with its nearest part, the object
is centred (bounding-box centre at the origin) and, with --target-size, scaled so that its largest
extent is that many metres. An object that falls apart into disconnected pieces is refused unless
--allow-pieces. Anything that cannot be fixed raises ValueError naming the file, the part and the
problem, and what to do about it. Each import prints its size, volume, density, mass and pieces, the
repairs made (every hole filled), and warns (MeshImportWarning) when the object seems to lie on its side
under the chosen --up (naming the --up that would stand it) or is implausibly heavy for its size.
One import of an id runs at a time (a lock per library entry); --overwrite says that datasets built on
the old geometry will warn when loaded. A MuJoCo object XML (PATH ending in .xml) is handed to
dataset_tools.import_mjcf.
"""
from __future__ import annotations

import math
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import trimesh

from mg_env.cli import Parser, UsageError, float_in, positive_float, run

MESH_EXTS = {".obj", ".stl", ".glb", ".gltf", ".ply", ".off"}
UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0}
# "auto": +y for glTF (the glTF 2.0 spec fixes +Y up), +z for every other format (mg_env's convention).
UP_AXES = ("auto", "x", "y", "z", "-x", "-y", "-z")
MIN_FACES = 4
MIN_VOLUME = 1e-9  # m^3 = 1 mm^3
SIZE_RANGE = (0.005, 2.0)  # m, largest extent: outside this the units are surely wrong (error)
SIZE_WARN = (0.02, 0.40)  # m: what the three hands can hold (a 2 cm pinch to a 40 cm handle); warning
# kg/m^3: from polystyrene foam (~15) to osmium (22590): anything outside is a typo or a unit mix-up.
DENSITY_RANGE = (10.0, 23000.0)
MAX_GAPS = 6  # pieces whose distance to the rest is measured and named in messages
FAN_PLANARITY = 0.1  # a hole is fan-filled when its loop deviates from a plane by < 10% of its size
# An id names the library folder, its hidden temp folder (id + ~30 characters) and the dataset shard files
# (<id>__<hand>.parquet): 100 characters stay well inside the 255-byte file-name limit of Linux file systems.
MAX_ID_CHARS = 100
# Up-axis sanity (check_up): the object "stands" under an up axis when, set on a table that way, it tips
# over only past STAND_TIP_DEG (the angle between the vertical and the line from its centre of mass to the
# nearest edge of its base): a 4 x 10 cm bottle on its base tips at ~22 deg, a 6 x 12 cm can at ~27, a mug
# at ~40. The chosen up looks wrong when a quarter turn would stand it that well and at least UP_TIP_RATIO
# times as firmly as it rests now (on its round side a can rolls: ~7 deg). A quarter turn only: a flip
# (+z -> -z) stands most objects too (a bowl on its rim), so it says nothing about the file's axes.
# Checked on the whole procedural library (built upright, tools lying): no warning with these values; the
# closest are hammers (their head end stands at <= 16 deg).
STAND_TIP_DEG = 20.0
UP_TIP_RATIO = 2.0
# The base is the hull's points within 0.5% of the object's size of its lowest point (0.6 mm for a 12 cm
# object): a tessellation's or a scan's unevenness, not a tilt (at 1%, a lying can's strip of "base" is
# wide enough to pass for a stable side).
BASE_TOLERANCE = 0.005
# Mass sanity: heavier than this is implausible for an object one hand holds (the heaviest procedural object,
# kettle_001, is 0.79 kg; a full 2-litre bottle is ~2 kg): usually a hollow object (a bowl, a kettle) modelled
# solid at a solid material's density. A warning: pass --mass with the real mass (or --density).
MAX_PLAUSIBLE_MASS_KG = 2.0


class MeshImportWarning(UserWarning):
    """Something about an imported mesh the user should check (size, pieces, overlaps, density)."""


def _slug(s: str) -> str:
    return re.sub(r"[^a-z0-9_]+", "_", s.lower()).strip("_") or "part"


def _scene_to_mesh(scene: trimesh.Scene) -> trimesh.Trimesh:
    # Scene.dump(concatenate=True) warns "DEPRECATED FOR REMOVAL" on every GLB in trimesh >= 4.5
    return scene.to_geometry() if hasattr(scene, "to_geometry") else scene.dump(concatenate=True)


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
        return {_slug(f.stem): (_load_single(f), f) for f in files}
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
            return {"body": (_scene_to_mesh(loaded), path)}
        return {k: (m, path) for k, m in _scene_parts(loaded, path).items()}
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{path}: contains no triangle mesh (got {type(loaded).__name__})")
    return {"body": (loaded, path)}


def _load_single(f: Path) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(str(f), process=False)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{f}: could not read mesh ({e})") from e
    m = _scene_to_mesh(loaded) if isinstance(loaded, trimesh.Scene) else loaded
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"{f}: contains no triangles")
    return m


def check_finite(mesh: trimesh.Trimesh, what: str) -> None:
    """A NaN/inf vertex would silently cut a corner off after repair: refuse it, saying where."""
    bad = ~np.isfinite(np.asarray(mesh.vertices, dtype=np.float64)).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{what}: {len(idx)} vertices are NaN or infinite (first: vertex {idx[0]}); "
                         "fix or re-export the file")


def up_transform(up: str, path: Path) -> tuple[np.ndarray, str]:
    """4x4 rotation taking the file's up axis to +z, and the axis actually used (after "auto")."""
    if up not in UP_AXES:
        raise ValueError(f"--up must be one of {UP_AXES}, got {up!r}")
    if up == "auto":
        up = "y" if path.suffix.lower() in (".glb", ".gltf") else "z"
    # the quarter/half turn about a horizontal axis that takes `up` to +z (so x stays x for a Y-up file)
    angle, axis = {"z": (0, "x"), "y": (90, "x"), "-y": (-90, "x"), "-z": (180, "x"),
                   "x": (-90, "y"), "-x": (90, "y")}[up]
    vec = {"x": [1, 0, 0], "y": [0, 1, 0]}[axis]
    return trimesh.transformations.rotation_matrix(np.radians(angle), vec), up


def _boundary_loops(mesh: trimesh.Trimesh) -> tuple[list[list[int]], int]:
    """Ordered vertex loops of the mesh's open edges (in face winding order), and the open-edge count."""
    idx = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    directed = np.asarray(mesh.edges)[idx]
    nxt: dict[int, int] = {}
    simple = True
    for a, b in directed.tolist():
        simple &= a not in nxt
        nxt[a] = b
    loops, seen = [], set()
    if simple:
        for start in nxt:
            if start in seen:
                continue
            loop, v = [], start
            while v not in seen and v in nxt:
                seen.add(v)
                loop.append(v)
                v = nxt[v]
            if v == start:
                loops.append(loop)
    return loops, len(directed)


def _hole_text(mesh: trimesh.Trimesh, loop: list[int]) -> str:
    v = mesh.vertices[loop]
    size = float(np.linalg.norm(v.max(0) - v.min(0)))
    c = v.mean(0)
    return f"{len(loop)} edges, {100 * size:.1f} cm across at ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m"


def _fan_fill(mesh: trimesh.Trimesh, notes: list[str]) -> trimesh.Trimesh:
    """Close every planar, star-shaped hole with a fan of triangles to its centroid (what trimesh's
    fill_holes does not do beyond quads). A hole that is not planar is left for the error message."""
    loops, _ = _boundary_loops(mesh)
    verts, faces = list(mesh.vertices), [mesh.faces]
    for loop in loops:  # each filled hole adds its centroid: index the vertices added so far too
        v = mesh.vertices[loop]
        c = v.mean(0)
        _, s, vt = np.linalg.svd(v - c)
        normal, size = vt[2], float(np.linalg.norm(v.max(0) - v.min(0)))
        if len(loop) < 3 or size == 0 or np.abs((v - c) @ normal).max() > FAN_PLANARITY * size:
            continue
        ci = len(verts)
        tris = np.array([[loop[(i + 1) % len(loop)], loop[i], ci] for i in range(len(loop))])
        pts = np.vstack([np.asarray(verts), c])
        n = np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]) @ normal
        if not (np.all(n > 0) or np.all(n < 0)):  # not star-shaped from the centroid: a fan would fold
            continue
        notes.append(f"filled a hole of {_hole_text(mesh, loop)} with a fan of {len(loop)} triangles")
        verts.append(c)
        faces.append(tris)
    if len(faces) == 1:
        return mesh
    return trimesh.Trimesh(np.asarray(verts), np.vstack(faces), process=True)


def _fill_small_holes(m: trimesh.Trimesh, notes: list[str]) -> None:
    """trimesh's fill_holes (triangles and quads) in place, with a note for each hole it closed."""
    before, n_open = _boundary_loops(m)
    texts = [_hole_text(m, lp) for lp in before]
    trimesh.repair.fill_holes(m)
    still = set() if m.is_watertight else {frozenset(lp) for lp in _boundary_loops(m)[0]}
    notes += [f"filled a hole of {t}" for lp, t in zip(before, texts) if frozenset(lp) not in still]
    if not before and m.is_watertight:  # open edges that form no simple loop, closed all the same
        notes.append(f"filled holes of {n_open} open edges in all")


def repair(mesh: trimesh.Trimesh, what: str, notes: list[str] | None = None) -> trimesh.Trimesh:
    """Make `mesh` a watertight, outward-oriented solid, or raise ValueError naming `what`, the holes
    left (size, place) and what to do. What was changed is appended to `notes`."""
    notes = [] if notes is None else notes
    if len(mesh.faces) < MIN_FACES:
        raise ValueError(f"{what}: degenerate mesh, only {len(mesh.faces)} faces (a closed solid needs >= {MIN_FACES})")
    check_finite(mesh, what)
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=True)
    m.merge_vertices()
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    if not m.is_watertight:
        _fill_small_holes(m, notes)
    if not m.is_watertight:
        trimesh.repair.fix_winding(m)
        m = _fan_fill(m, notes)
    trimesh.repair.fix_winding(m)
    trimesh.repair.fix_inversion(m, multibody=True)
    trimesh.repair.fix_normals(m, multibody=True)
    if not m.is_watertight:
        loops, n_open = _boundary_loops(m)
        holes = "; ".join(_hole_text(m, lp) for lp in loops[:3]) or "edges shared by more than two faces"
        raise ValueError(
            f"{what}: not watertight and could not be repaired ({n_open} open edges remain in "
            f"{len(loops) or 'non-simple'} hole(s): {holes}; positions in metres, file frame after "
            "--units/--scale/--up). Close the hole(s) in a mesh editor (Blender: select the boundary, "
            "Face > Fill; MeshLab: Filters > Remeshing > Close Holes), or leave this part out with --parts.")
    if len(m.faces) < MIN_FACES or abs(m.volume) < MIN_VOLUME:
        raise ValueError(f"{what}: degenerate mesh (volume {abs(m.volume):.3g} m^3, {len(m.faces)} faces): "
                         "flat or empty, not a solid")
    if m.volume < 0:
        m.invert()
    return _merge_shells(m, what, notes)


def _merge_shells(m: trimesh.Trimesh, what: str, notes: list[str]) -> trimesh.Trimesh:
    """Union the closed shells of one part, so that overlapping shells do not count their volume twice."""
    shells = m.split(only_watertight=False)
    if len(shells) < 2:
        return m
    from mg_env.objects.procedural import union

    u = union(list(shells))
    if not u.is_watertight:
        raise ValueError(f"{what}: its {len(shells)} shells could not be unioned into a watertight solid")
    before, after = sum(abs(s.volume) for s in shells), float(u.volume)
    if after < before * (1 - 1e-6):
        msg = (f"{what}: {len(shells)} shells overlap; unioned them (volume {1e6 * before:.4g} -> "
               f"{1e6 * after:.4g} cm^3, {100 * (before / after - 1):.0f}% would have been counted twice)")
        notes.append(msg)
        warnings.warn(msg, MeshImportWarning, stacklevel=3)
    return u


def pieces(mesh: trimesh.Trimesh, labels: np.ndarray, part_names: list[str]) -> list[dict]:
    """Connected pieces of the assembled mesh, largest first: faces, parts, size and gap to the rest (m;
    None beyond the MAX_GAPS largest)."""
    comps = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), min_len=1)
    comps = sorted(comps, key=lambda c: -mesh.area_faces[c].sum())
    out = []
    for i, faces in enumerate(comps):
        sub = mesh.submesh([faces], append=True)
        gap = None  # measured for the largest MAX_GAPS pieces only (a scan can have thousands of specks)
        if len(comps) == 1:
            gap = 0.0
        elif i < MAX_GAPS:
            import open3d as o3d

            rest = mesh.submesh([np.setdiff1d(np.arange(len(mesh.faces)), faces)], append=True)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.asarray(rest.vertices, dtype=np.float32)),
                                o3d.core.Tensor(np.asarray(rest.faces, dtype=np.uint32)))
            gap = float(scene.compute_distance(o3d.core.Tensor(np.asarray(sub.vertices, dtype=np.float32))).numpy().min())
        names = [part_names[k] for k in np.unique(labels[faces])]
        out.append({"faces": int(len(faces)), "parts": names, "extents_m": [float(x) for x in sub.extents],
                    "center_m": [float(x) for x in sub.bounds.mean(0)], "gap_m": gap})
    return out


def _pieces_text(ps: list[dict]) -> str:
    text = "; ".join(f"piece {i + 1} (part {'+'.join(p['parts'])}, {p['faces']} faces, "
                     f"{100 * max(p['extents_m']):.1f} cm, centre z {100 * p['center_m'][2]:.1f} cm, "
                     f"{100 * p['gap_m']:.1f} cm from the rest)" for i, p in enumerate(ps[:MAX_GAPS]) if i > 0)
    return text + (f"; and {len(ps) - MAX_GAPS} smaller pieces" if len(ps) > MAX_GAPS else "")


def check_mass_args(density: float | None, mass: float | None) -> None:
    """--density / --mass before any work: positive, finite, a plausible density; not both."""
    lo, hi = DENSITY_RANGE
    if density is not None and mass is not None:
        raise ValueError("give --density or --mass, not both")
    if mass is not None and not (math.isfinite(mass) and mass > 0):
        raise ValueError(f"--mass must be a positive finite number of kg, got {mass}")
    if density is not None and not (math.isfinite(density) and lo <= density <= hi):
        raise ValueError(f"--density must be a finite number within {lo:g}-{hi:g} kg/m^3 (foam to osmium), "
                         f"got {density}")


def resolve_density(category: str, density: float | None, mass: float | None, volume: float) -> tuple[float, str]:
    """(density kg/m^3, where it came from). Validates --density / --mass: positive, finite, plausible."""
    from mg_env.objects import CATEGORIES
    from mg_env.objects.asset import DEFAULT_DENSITY

    lo, hi = DENSITY_RANGE
    check_mass_args(density, mass)
    if mass is not None:
        density, source = mass / volume, f"--mass {mass:g} kg / volume {1e6 * volume:.4g} cm^3"
        if not lo <= density <= hi:
            raise ValueError(f"--mass {mass:g} kg over a volume of {1e6 * volume:.4g} cm^3 means a density of "
                             f"{density:.4g} kg/m^3, outside the plausible {lo:g}-{hi:g} kg/m^3 (wrong --mass or --units?)")
        return float(density), source
    if density is not None:
        return float(density), "--density"
    if category in CATEGORIES:
        return float(CATEGORIES[category].density), f"category {category!r}"
    msg = (f"density {DEFAULT_DENSITY:g} kg/m^3 (the default: {category!r} is not a built-in category; "
           "pass --density or --mass for a true mass)")
    warnings.warn(msg, MeshImportWarning, stacklevel=4)  # the caller of import_mesh
    return DEFAULT_DENSITY, "default (unknown category; pass --density or --mass)"


def check_object_id(object_id: str, flag: str = "--id") -> str:
    """An id as given: lower-case letters, digits and '_', at most MAX_ID_CHARS (it names files)."""
    if len(object_id) > MAX_ID_CHARS:
        raise ValueError(f"{flag} is {len(object_id)} characters long; an id has at most {MAX_ID_CHARS} "
                         "(it names the library folder and the dataset files)" +
                         ("" if flag == "--id" else ": pass a shorter --id"))
    oid = _slug(object_id)
    if oid != object_id:
        raise ValueError(f"{flag} {object_id!r} is not a valid id (lower-case letters, digits and '_'); "
                         f"did you mean {oid!r}?")
    return oid


def solid_parts(path: Path, parts: list[str] | None, scale: float, up: str,
                notes: list[str]) -> tuple[dict[str, trimesh.Trimesh], str]:
    """The selected parts of `path` in metres, +z up, each repaired to a watertight solid; and the up
    axis used. What repair changed is appended to `notes`."""
    placed, up_used = placed_parts(path, parts, scale, up)
    return {name: repair(m, f"{src} (part {name!r})", notes) for name, (m, src) in placed.items()}, up_used


def placed_parts(path: Path, parts: list[str] | None, scale: float,
                 up: str) -> tuple[dict[str, tuple[trimesh.Trimesh, Path]], str]:
    """{part: (mesh in metres, +z up, not yet repaired; its file)} of the selected parts, and the up axis used."""
    raw = read_parts(path)
    if parts:
        want = [_slug(p) for p in parts]
        if len(raw) == 1 and len(want) == 1:
            raw = {want[0]: next(iter(raw.values()))}
        missing = [p for p in want if p not in raw]
        if missing:
            raise ValueError(f"{path}: parts {missing} not found; the file/folder has parts {sorted(raw)}")
        raw = {p: raw[p] for p in want}
    rot, up_used = up_transform(up, path)
    placed = {}
    for name, (m, src) in raw.items():
        check_finite(m, f"{src} (part {name!r})")
        m = m.copy()
        m.apply_scale(scale)
        m.apply_transform(rot)
        placed[name] = (m, src)
    return placed, up_used


def _size_error(path: Path, size: float, units: str, scale: float) -> ValueError:
    """The object's size is outside SIZE_RANGE: say so, and which --units would make it graspable."""
    fits = [u for u in sorted(UNITS, key=UNITS.get)
            if SIZE_WARN[0] <= size / UNITS[units] * UNITS[u] <= SIZE_WARN[1]] if scale == 1.0 else []
    hint = " or ".join(f"--units {u}, which makes it {100 * size / UNITS[units] * UNITS[u]:.3g} cm" for u in fits)
    return ValueError(f"{path}: object is {size:.4g} m across after --units {units} --scale {scale:g}; expected "
                      f"{SIZE_RANGE[0]}-{SIZE_RANGE[1]} m (wrong --units? {'did you mean ' + hint + '? ' if hint else ''}"
                      "or use --target-size)")


_AXIS_NAMES = {(0, 1): "x", (0, -1): "-x", (1, 1): "y", (1, -1): "-y", (2, 1): "z", (2, -1): "-z"}


def tip_angle(mesh: trimesh.Trimesh, up: np.ndarray) -> float:
    """Degrees the object, set on a table with `up` vertical, can be tilted before it tips over: the angle
    at the centre of mass between the vertical and the nearest edge of its base (BASE_TOLERANCE). Negative:
    it falls at once; about 0: it rests on an edge or a line (rolls)."""
    from scipy.spatial import ConvexHull, QhullError

    v = mesh.convex_hull.vertices
    h = v @ up
    base = v[h <= h.min() + BASE_TOLERANCE * float(mesh.extents.max())]
    e1 = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    c = np.asarray(mesh.center_mass)
    try:
        eq = ConvexHull(np.c_[base @ e1, base @ e2]).equations
        inside = float(np.min(-(eq[:, :2] @ np.array([c @ e1, c @ e2]) + eq[:, 2])))
    except (QhullError, ValueError):  # a base of one point or a line
        inside = 0.0
    return float(np.degrees(np.arctan2(inside, c @ up - h.min())))


def check_up(mesh: trimesh.Trimesh, up_used: str, path: Path) -> str | None:
    """A warning text when the object lies on its side under `up_used` but a quarter turn (another --up)
    would stand it (STAND_TIP_DEG, UP_TIP_RATIO); None when it looks upright."""
    now = tip_angle(mesh, np.array([0.0, 0.0, 1.0]))
    rot, _ = up_transform(up_used, path)
    best = None
    for axis in (0, 1):
        for sign in (1, -1):
            d = np.zeros(3)
            d[axis] = sign
            t = tip_angle(mesh, d)
            if best is None or t > best[0] + 1e-6:  # a tie (a symmetric object): the positive axis
                best = (t, d)
    t, d = best
    if t < STAND_TIP_DEG or t < UP_TIP_RATIO * max(now, 0.0):
        return None
    file_axis = rot[:3, :3].T @ d  # the file's axis that the quarter turn would put up
    k = int(np.argmax(np.abs(file_axis)))
    flag = _AXIS_NAMES[(k, int(np.sign(file_axis[k])))]
    return (f"{path}: with --up {up_used} the object seems to lie on its side (it tips over at {now:.0f} deg), "
            f"but with --up {flag} it would stand on a base (tips at {t:.0f} deg): if it should stand, import it "
            f"again with --up {flag} --overwrite")


def check_mass(mass: float, size: float, density_source: str, path: Path) -> str | None:
    """A warning text when the mass is implausible for an object a hand holds (MAX_PLAUSIBLE_MASS_KG)."""
    if mass <= MAX_PLAUSIBLE_MASS_KG:
        return None
    return (f"{path}: mass {mass:.2f} kg ({100 * size:.1f} cm across, density from {density_source}) is more than "
            f"the {MAX_PLAUSIBLE_MASS_KG:g} kg an object held in one hand plausibly weighs: a hollow object "
            "modelled solid? pass --mass with its real mass (or --density)")


def entry_lock(root: Path, object_id: str):
    """Hold the library entry's lock (ROOT/.locks/<id>.lock) for one import: a second import of the same
    id at the same time gets a one-line FolderBusy instead of replacing the first or deleting its files."""
    from mg_env.cache import exclusive_lock

    return exclusive_lock(Path(root) / ".locks" / f"{object_id}.lock",
                          f"{Path(root) / object_id} is being imported by another process ({{who}}); wait for it "
                          "to finish, or choose another --id")


def import_mesh(path, category: str, parts: list[str] | None = None, units: str = "m",
                library: str | Path | None = None, object_id: str | None = None,
                density: float | None = None, overwrite: bool = False, *, scale: float = 1.0,
                up: str = "auto", target_size: float | None = None, mass: float | None = None,
                allow_pieces: bool = False) -> str:
    """Import `path` into the library; returns the new object id (details in its meta.json)."""
    from mg_env.objects import CATEGORIES, PRIMITIVES
    from mg_env.objects.library import library_root

    path = Path(path)
    if units not in UNITS:
        raise ValueError(f"units must be one of {sorted(UNITS)}, got {units!r}")
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale must be a positive finite number, got {scale}")
    if target_size is not None and not (math.isfinite(target_size) and SIZE_RANGE[0] <= target_size <= SIZE_RANGE[1]):
        raise ValueError(f"--target-size is the largest extent in metres, within {SIZE_RANGE[0]}-{SIZE_RANGE[1]}; "
                         f"got {target_size}")
    check_mass_args(density, mass)
    oid = (check_object_id(object_id) if object_id else
           check_object_id(f"{_slug(category)}_{_slug(path.stem)}", "the id made of --category and the file name"))
    category = _slug(category)
    root = Path(library) if library is not None else library_root()
    builtin = oid in PRIMITIVES or (oid.rpartition("_")[0] in CATEGORIES and oid.rpartition("_")[2].isdigit())
    if builtin:
        raise ValueError(f"id {oid!r} is reserved for a built-in object; pass --id")
    with entry_lock(root, oid):  # from the existence check to the swap: one import of this id at a time
        if (root / oid / "meta.json").exists() and not overwrite:
            raise ValueError(f"{root / oid} already exists (use --overwrite or another --id)")
        _import_locked(path, category, parts, units, root, oid, density, scale=scale, up=up,
                       target_size=target_size, mass=mass, allow_pieces=allow_pieces)
    return oid


def _import_locked(path: Path, category: str, parts: list[str] | None, units: str, root: Path, oid: str,
                   density: float | None, *, scale: float, up: str, target_size: float | None,
                   mass: float | None, allow_pieces: bool) -> None:
    """The import itself (`import_mesh`, holding the entry's lock)."""
    import mg_env.objects as objects
    from mg_env.objects.library import write_library_object
    from mg_env.objects.procedural import assemble

    notes: list[str] = []
    placed, up_used = placed_parts(path, parts, UNITS[units] * scale, up)
    lo = np.min([m.bounds[0] for m, _ in placed.values()], axis=0)
    hi = np.max([m.bounds[1] for m, _ in placed.values()], axis=0)
    raw_size = float((hi - lo).max())
    if target_size is not None and raw_size > 0:  # before repair: a mesh in wrong units is rescued, not "degenerate"
        for m, _ in placed.values():
            m.apply_scale(target_size / raw_size)
        scale *= target_size / raw_size
    elif not SIZE_RANGE[0] <= raw_size <= SIZE_RANGE[1]:
        raise _size_error(path, raw_size, units, scale)
    meshes = {name: repair(m, f"{src} (part {name!r})", notes) for name, (m, src) in placed.items()}
    names = list(meshes)
    mesh, labels = assemble(meshes, names, what=str(path))
    size = float(mesh.extents.max())
    if target_size is not None:
        mesh.apply_scale(target_size / size)
        scale, size = scale * target_size / size, target_size
    if not SIZE_RANGE[0] <= size <= SIZE_RANGE[1]:
        raise _size_error(path, size, units, scale)
    if not SIZE_WARN[0] <= size <= SIZE_WARN[1]:
        warnings.warn(f"{path}: object is {100 * size:.1f} cm across, outside the {100 * SIZE_WARN[0]:g}-"
                      f"{100 * SIZE_WARN[1]:g} cm the hands can grasp; check --units / --scale / --target-size",
                      MeshImportWarning, stacklevel=3)
    ps = pieces(mesh, labels, names)
    if len(ps) > 1:
        msg = (f"{path}: the object falls apart into {len(ps)} disconnected pieces: {_pieces_text(ps)}. "
               "Parts exported in different frames are a common cause")
        if not allow_pieces:
            raise ValueError(msg + "; move them so they touch, import fewer --parts, or pass --allow-pieces "
                                   "to import the pieces as one rigid object anyway")
        notes.append(msg)
        warnings.warn(msg + " (imported anyway: --allow-pieces)", MeshImportWarning, stacklevel=3)
    dens, dens_source = resolve_density(category, density, mass, float(mesh.volume))
    checks = [m for m in (check_up(mesh, up_used, path), check_mass(dens * float(mesh.volume), size, dens_source, path))
              if m]
    for msg in checks:
        warnings.warn(msg, MeshImportWarning, stacklevel=3)
    meta = {
        "object_id": oid, "category": category, "part_names": names, "density": dens,
        "density_source": dens_source, "mass_kg": dens * float(mesh.volume),
        "source": "imported", "source_path": str(path.resolve()), "units": units, "scale": float(scale),
        "up": up_used, "n_faces": int(len(mesh.faces)), "volume_m3": float(mesh.volume),
        "extents_m": [float(x) for x in mesh.extents], "pieces": ps, "repairs": notes,
        "warnings": checks,  # up axis and mass sanity (check_up, check_mass)
    }
    write_library_object(root, oid, mesh, labels, meta)
    objects.load_asset.cache_clear()  # this process must not go on judging with the replaced geometry


def summary(meta: dict) -> str:
    """What a user should see after an import: size, volume, density (and why), mass, pieces."""
    ext = " x ".join(f"{100 * x:.1f}" for x in meta["extents_m"])
    return "\n".join([
        f"imported {meta['object_id']} (category {meta['category']}, parts {', '.join(meta['part_names'])})",
        f"  size      {ext} cm (x y z, +z up; file up axis {meta['up']}, scale to metres {UNITS[meta['units']] * meta['scale']:g})",
        f"  volume    {1e6 * meta['volume_m3']:.4g} cm^3",
        f"  density   {meta['density']:.4g} kg/m^3 ({meta['density_source']})",
        f"  mass      {1000 * meta['mass_kg']:.4g} g",
        f"  pieces    {len(meta['pieces'])}",
        *(f"  note      {n}" for n in meta["repairs"]),
    ])


def _mjcf_main(argv: list[str]) -> int:
    """A MuJoCo object XML goes to dataset_tools.import_mjcf (its own flags), when that module is there."""
    import importlib

    try:
        mod = importlib.import_module("dataset_tools.import_mjcf")
    except ModuleNotFoundError as e:
        if e.name != "dataset_tools.import_mjcf":
            raise
        raise UsageError("path: MuJoCo XML import is not available in this installation (no "
                         "dataset_tools.import_mjcf); export the object's meshes (OBJ/STL/GLB) and import those") from None
    return mod.main(argv)


def add_entry_arguments(ap) -> None:
    """The options of a library entry that every importer shares: mass, pieces, library, id, overwrite."""
    mass = ap.add_mutually_exclusive_group()
    mass.add_argument("--density", type=float_in(*DENSITY_RANGE), default=None,
                      help=f"kg/m^3, {DENSITY_RANGE[0]:g}-{DENSITY_RANGE[1]:g} (default: the category's)")
    mass.add_argument("--mass", type=positive_float, default=None, help="kg; the density becomes mass / volume")
    ap.add_argument("--allow-pieces", action="store_true", help="import an object of disconnected pieces")
    ap.add_argument("--library", default=None, help="library folder (default $MG_ENV_LIBRARY or the cache)")
    ap.add_argument("--id", dest="object_id", default=None, help="object id: lower-case letters, digits, _")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing entry (atomically)")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(t.lower().endswith(".xml") for t in argv if not t.startswith("-")):  # a MuJoCo object XML
        return _mjcf_main(argv)
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="mesh file (OBJ/STL/GLB/GLTF/PLY/OFF) or folder with one file per part "
                    "(a MuJoCo .xml goes to dataset_tools.import_mjcf)")
    ap.add_argument("--category", required=True, help="a category of mg_env.objects (its parts, density) or a new name")
    ap.add_argument("--parts", nargs="+", default=None, help="part names to import, in label order")
    ap.add_argument("--units", default="m", choices=sorted(UNITS), help="unit of the file's coordinates")
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--scale", type=positive_float, default=1.0, help="extra factor after --units")
    size.add_argument("--target-size", type=float_in(*SIZE_RANGE), default=None,
                      help="scale so that the largest extent is this many metres (e.g. 0.12)")
    ap.add_argument("--up", default="auto", choices=UP_AXES,
                    help="the file's up axis, turned to +z (auto: y for GLB/GLTF as glTF specifies, else z)")
    add_entry_arguments(ap)
    a = ap.parse_args(argv)
    from mg_env.objects.library import library_metas, library_root

    root = Path(a.library) if a.library is not None else library_root()
    before = set(library_metas(root)) if a.overwrite else set()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MeshImportWarning)
        oid = import_mesh(a.path, a.category, a.parts, a.units, a.library, a.object_id, a.density,
                          a.overwrite, scale=a.scale, up=a.up, target_size=a.target_size, mass=a.mass,
                          allow_pieces=a.allow_pieces)
    for w in caught:
        if issubclass(w.category, MeshImportWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    print(summary(library_metas(root)[oid]))
    if oid in before:
        print(f"note: {oid} replaced; datasets built on its old geometry warn when loaded (GeometryWarning naming "
              f"{oid}): their grasps were judged on the old mesh, re-judge them (python -m dataset_tools.rejudge) "
              "or rebuild", file=sys.stderr)
    return 0


def cli() -> None:
    """Console entry point `mg-import-mesh`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
