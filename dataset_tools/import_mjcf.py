"""Import a MuJoCo object XML (MJCF) into the user object library.

    python -m dataset_tools.import_mesh PATH.xml --category mug [--scale S] [--density KG_M3 | --mass KG]
        [--allow-pieces] [--library DIR] [--id ID] [--overwrite]
    (or python -m dataset_tools.import_mjcf PATH.xml ...: the same arguments)

What is read from the XML, with nothing to edit by hand:
* the geoms of every body, placed by the body chain's and the geom's `pos` and orientation (`quat`,
  `axisangle`, `euler` with the compiler's `angle` / `eulerseq`, `xyaxes`, `zaxis`; `fromto` for
  capsules and cylinders) and each mesh asset's `scale` (and `refpos` / `refquat`), in the XML's world
  frame: MuJoCo's frame is +z up and in metres, so the object comes out upright and in metres (`--scale`
  is only an extra factor, e.g. for an object the XML's author shrank to fit a scene). Class defaults
  (`<default>`, `class`, `childclass`) apply as in MuJoCo.
* the visual model: the geoms that collide with nothing (contype = conaffinity = 0) when the XML has
  such geoms, else every geom. Each visual geom is one part (named after the geom, else its mesh without a
  `_vis` suffix; a lone part is "body"); a mesh file with several named sub-meshes (OBJ objects) gives
  one part per sub-mesh.
  Mesh files: MuJoCo's binary MSH, and OBJ / STL / every other format `import_mesh` reads. Each part is
  repaired into a watertight solid by `import_mesh.repair` (loose specks of < 4 faces, not solids, are
  dropped first and noted), the parts are unioned and labelled by `procedural.assemble`, centred.
* the collision model: the XML's colliding geoms (when it has visual-only geoms as well), each one convex
  piece: a box's 8 corners, a cylinder's or capsule's or sphere's or ellipsoid's tessellation, a mesh's
  convex hull (what MuJoCo collides with). They are written into the library entry with the mesh, moved
  and scaled with it, so no CoACD runs and nothing is computed per machine: the same XML gives the same
  collision model everywhere. An XML with no separate collision geoms keeps each geom's own piece when
  every geom is convex, else its collision model is CoACD's decomposition of the visual mesh, computed
  on first use by the library (as for `import_mesh`), since MuJoCo's convex hull of a concave mesh would
  fill a mug's cavity.
* the mass: the category's density (`import_mesh.resolve_density`; `--density` / `--mass` override),
  with a warning when the mass is implausible for the object's size (MASS_PER_BOX_VOLUME).
"""
from __future__ import annotations

import math
import sys
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mg_env.cli import Parser, positive_float, run

from .import_mesh import (MIN_FACES, SIZE_RANGE, SIZE_WARN, MeshImportWarning, _slug, add_entry_arguments,
                          check_finite, check_mass_args, check_object_id, entry_lock, pieces, read_parts, repair,
                          resolve_density, summary)

# A cylinder's / capsule's circle is a regular polygon of this many corners in the collision model: its
# radius is at most r * (1 - cos(pi / 32)) = 0.5 % short between corners (0.1 mm on a 2 cm can).
ROUND_SEGMENTS = 32
# A sphere or ellipsoid as an icosphere of this subdivision (162 vertices): 0.6 % of its radius short at worst.
SPHERE_SUBDIVISIONS = 2
# A collision mesh geom collides as its convex hull (MuJoCo's rule): warn when the hull is more than this
# many times the mesh's volume, i.e. the hull fills a cavity (a mug's inside) the visual model shows open.
CONVEX_WARN_RATIO = 1.5
# The collision model's bounding box should cover the visual model's: a face of the box off by more than
# this (absolute, or relative to the object's size) means the two do not describe the same object (a wrong
# transform in the file): a warning.
BOX_AGREEMENT_M = 0.01
BOX_AGREEMENT_REL = 0.15
# Mass sanity: mass / bounding-box volume, kg/m^3, from an open wicker basket or a foam box (~20) to a solid
# ceramic or glass block (~2500); outside it the density does not fit the object's size: a warning.
MASS_PER_BOX_VOLUME = (20.0, 2500.0)
MSH_HEADER_INTS = 4  # MuJoCo MSH: int32 nvertex, nnormal, ntexcoord, nface, then the arrays
PRIMITIVES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")


@dataclass
class Geom:
    """One geom of the XML in the world frame of the file (metres before `scale`)."""

    name: str
    kind: str  # "mesh" or one of PRIMITIVES
    transform: np.ndarray  # 4x4, geom frame -> world
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mesh: str | None = None  # mesh asset name
    visual_only: bool = False


@dataclass
class MeshAsset:
    name: str
    file: Path | None
    scale: np.ndarray
    ref: np.ndarray  # 4x4 from refpos / refquat: vertex coordinates are relative to this frame
    inline: tuple[np.ndarray, np.ndarray] | None = None  # vertex= / face= given in the XML


# ---------------------------------------------------------------------------------------------- reading
def read_msh(path: Path) -> trimesh.Trimesh:
    """MuJoCo's legacy binary mesh: 4 int32 counts (vertices, normals, texture coordinates, faces), then
    float32 vertices (3 each), normals (3), texcoords (2) and int32 faces (3). Normals and texcoords unused."""
    data = Path(path).read_bytes()
    if len(data) < 4 * MSH_HEADER_INTS:
        raise ValueError(f"{path}: not a MuJoCo MSH file (only {len(data)} bytes)")
    nv, nn, nt, nf = (int(x) for x in np.frombuffer(data[:16], np.int32))
    expect = 16 + 4 * (3 * nv + 3 * nn + 2 * nt + 3 * nf)
    if min(nv, nn, nt, nf) < 0 or expect != len(data):
        raise ValueError(f"{path}: not a MuJoCo MSH file (header says {nv} vertices, {nf} faces: {expect} bytes; "
                         f"the file has {len(data)})")
    verts = np.frombuffer(data, np.float32, 3 * nv, 16).reshape(-1, 3).astype(np.float64)
    off = 16 + 4 * (3 * nv + 3 * nn + 2 * nt)
    faces = np.frombuffer(data, np.int32, 3 * nf, off).reshape(-1, 3)
    if nf == 0 or faces.min() < 0 or faces.max() >= nv:
        raise ValueError(f"{path}: MSH faces index vertices outside 0..{nv - 1}")
    return trimesh.Trimesh(verts, faces, process=False)


def _floats(text: str | None, n: int | None, what: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        v = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{what}: expected numbers, got {text!r}") from None
    if n is not None and len(v) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {text!r}")
    if not np.isfinite(v).all():
        raise ValueError(f"{what}: NaN or infinite value in {text!r}")
    return v


class _Compiler:
    def __init__(self, root: ET.Element, xml: Path):
        c = root.find("compiler")
        a = {} if c is None else c.attrib
        self.degrees = a.get("angle", "degree") == "degree"  # MJCF's default unit of angles is the degree
        self.eulerseq = a.get("eulerseq", "xyz")
        base = xml.parent
        self.meshdir = base / a.get("meshdir", a.get("assetdir", ""))


def _rotation(el: ET.Element, attrs: dict, comp: _Compiler, what: str) -> np.ndarray:
    """3x3 rotation of an element's frame from whichever orientation attribute it has (one at most)."""
    given = [k for k in ("quat", "axisangle", "euler", "xyaxes", "zaxis") if k in attrs]
    if len(given) > 1:
        raise ValueError(f"{what}: more than one orientation ({', '.join(given)}); MuJoCo allows one")
    if not given:
        return np.eye(3)
    k = given[0]
    if k == "quat":
        q = _floats(attrs[k], 4, f"{what} quat")
        if np.linalg.norm(q) == 0:
            raise ValueError(f"{what}: quat is zero")
        return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # MuJoCo: w x y z
    if k == "axisangle":
        v = _floats(attrs[k], 4, f"{what} axisangle")
        ang = math.radians(v[3]) if comp.degrees else v[3]
        n = np.linalg.norm(v[:3])
        if n == 0:
            raise ValueError(f"{what}: axisangle axis is zero")
        return Rotation.from_rotvec(v[:3] / n * ang).as_matrix()
    if k == "euler":
        v = _floats(attrs[k], 3, f"{what} euler")
        seq = comp.eulerseq
        # MuJoCo: lower case = axes that move with the frame (intrinsic); scipy: upper case = intrinsic
        return Rotation.from_euler(seq.swapcase(), v, degrees=comp.degrees).as_matrix()
    if k == "zaxis":
        z = _floats(attrs[k], 3, f"{what} zaxis")
        z = z / np.linalg.norm(z)
        r, _ = Rotation.align_vectors([z], [[0, 0, 1]])
        return r.as_matrix()
    v = _floats(attrs[k], 6, f"{what} xyaxes")
    x = v[:3] / np.linalg.norm(v[:3])
    y = v[3:] - x * (x @ v[3:])
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def _frame(el: ET.Element, attrs: dict, comp: _Compiler, what: str) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = _rotation(el, attrs, comp, what)
    pos = _floats(attrs.get("pos"), 3, f"{what} pos")
    if pos is not None:
        t[:3, 3] = pos
    return t


class _Defaults:
    """MuJoCo's default classes: {class: {element tag: attributes}}, each class inheriting its parent's."""

    def __init__(self, root: ET.Element):
        self.classes: dict[str, dict[str, dict]] = {}
        for top in root.findall("default"):
            self._walk(top, "main", {})

    def _walk(self, el: ET.Element, name: str, inherited: dict) -> None:
        mine = {tag: dict(a) for tag, a in inherited.items()}
        for child in el:
            if child.tag != "default":
                mine.setdefault(child.tag, {}).update(child.attrib)
        self.classes[name] = mine
        for child in el.findall("default"):
            self._walk(child, child.get("class", name), mine)

    def attrs(self, el: ET.Element, cls: str) -> dict:
        name = el.get("class", cls)
        if name not in self.classes and name != "main":
            raise ValueError(f"<{el.tag} class={name!r}>: no such default class")
        return {**self.classes.get(name, {}).get(el.tag, {}), **el.attrib}


def read_mjcf(path: Path) -> tuple[list[Geom], dict[str, MeshAsset]]:
    """Every geom of the XML's worldbody (world frame of the file) and the mesh assets they use."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{path}: not a readable XML file ({e})") from e
    if root.tag != "mujoco":
        raise ValueError(f"{path}: not a MuJoCo XML (root element <{root.tag}>, expected <mujoco>)")
    if root.find(".//include") is not None:
        raise ValueError(f"{path}: <include> is not supported; import the file it includes, or inline it")
    comp = _Compiler(root, path)
    defaults = _Defaults(root)
    meshes: dict[str, MeshAsset] = {}
    for asset in root.findall("asset"):
        for m in asset.findall("mesh"):
            a = defaults.attrs(m, "main")
            file = a.get("file")
            name = a.get("name") or (Path(file).stem if file else None)
            if name is None:
                raise ValueError(f"{path}: a <mesh> has neither name nor file")
            what = f"{path}: mesh {name!r}"
            scale = _floats(a.get("scale"), 3, f"{what} scale")
            scale = np.ones(3) if scale is None else scale
            if np.any(scale == 0):
                raise ValueError(f"{what}: scale {a.get('scale')!r} has a zero")
            ref = np.eye(4)
            if "refquat" in a:
                ref[:3, :3] = _rotation(m, {"quat": a["refquat"]}, comp, f"{what} refquat")
            if "refpos" in a:
                ref[:3, 3] = _floats(a["refpos"], 3, f"{what} refpos")
            inline = None
            if file is None:
                v = _floats(a.get("vertex"), None, f"{what} vertex")
                f = _floats(a.get("face"), None, f"{what} face")
                if v is None or f is None or len(v) % 3 or len(f) % 3:
                    raise ValueError(f"{what}: needs a file, or vertex= and face= (3 numbers each)")
                inline = (v.reshape(-1, 3), f.reshape(-1, 3).astype(np.int64))
            meshes[name] = MeshAsset(name, None if file is None else comp.meshdir / file, scale, ref, inline)
    world = root.find("worldbody")
    if world is None:
        raise ValueError(f"{path}: no <worldbody>")
    geoms: list[Geom] = []

    def walk(body: ET.Element, t_parent: np.ndarray, cls: str, label: str) -> None:
        for i, g in enumerate(body.findall("geom")):
            a = defaults.attrs(g, cls)
            kind = a.get("type", "sphere")
            name = a.get("name") or ""
            what = f"{path}: geom {name or f'{i} of body {label!r}'}"
            if kind not in PRIMITIVES and kind != "mesh":
                raise ValueError(f"{what}: type {kind!r} is not an object part (use {', '.join(PRIMITIVES)} or mesh)")
            size = _floats(a.get("size"), None, f"{what} size")
            size = np.zeros(3) if size is None else np.pad(size, (0, max(0, 3 - len(size))))[:3]
            if "fromto" in a:
                if kind not in ("capsule", "cylinder"):
                    raise ValueError(f"{what}: fromto is supported for capsules and cylinders, not {kind}")
                ft = _floats(a["fromto"], 6, f"{what} fromto")
                axis = ft[3:] - ft[:3]
                r, _ = Rotation.align_vectors([axis / np.linalg.norm(axis)], [[0, 0, 1]])
                local = np.eye(4)
                local[:3, :3], local[:3, 3] = r.as_matrix(), (ft[:3] + ft[3:]) / 2
                size[1] = np.linalg.norm(axis) / 2
            else:
                local = _frame(g, a, comp, what)
            mesh = a.get("mesh") if kind == "mesh" else None
            if kind == "mesh" and mesh not in meshes:
                raise ValueError(f"{what}: mesh {mesh!r} is not among the assets {sorted(meshes)}")
            visual_only = int(a.get("contype", 1)) == 0 and int(a.get("conaffinity", 1)) == 0
            geoms.append(Geom(name, kind, t_parent @ local, size, mesh, visual_only))
        for j, child in enumerate(body.findall("body")):
            a = defaults.attrs(child, cls)
            child_label = child.get("name") or f"{label}/{j}"
            walk(child, t_parent @ _frame(child, a, comp, f"{path}: body {child_label!r}"),
                 child.get("childclass", cls), child_label)

    walk(world, np.eye(4), "main", "world")
    if not geoms:
        raise ValueError(f"{path}: the XML has no geoms")
    return geoms, meshes


# -------------------------------------------------------------------------------------- geometry
def _mesh_parts(asset: MeshAsset, xml: Path) -> dict[str, trimesh.Trimesh]:
    """{sub-mesh name: mesh} of a mesh asset, in the mesh's own frame after scale and refpos/refquat."""
    if asset.inline is not None:
        raw = {"": trimesh.Trimesh(*asset.inline, process=False)}
    elif asset.file is None or not asset.file.exists():
        raise ValueError(f"{xml}: mesh {asset.name!r}: file {asset.file} not found")
    elif asset.file.suffix.lower() == ".msh":
        raw = {"": read_msh(asset.file)}
    else:
        parts = read_parts(asset.file)
        raw = {"" if len(parts) == 1 else k: m for k, (m, _src) in parts.items()}
    out = {}
    to_ref = np.linalg.inv(asset.ref)
    for k, m in raw.items():
        check_finite(m, f"{asset.file or xml} (mesh {asset.name!r})")
        m = trimesh.Trimesh(np.asarray(m.vertices, dtype=np.float64) * asset.scale, np.asarray(m.faces), process=False)
        m.apply_transform(to_ref)
        out[k] = m
    return out


def _primitive_mesh(g: Geom, what: str) -> trimesh.Trimesh:
    """A primitive geom as a triangle mesh in its own frame (MuJoCo's sizes: half-extents, radii, half-lengths)."""
    s = g.size
    if np.any(s[:{"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3}[g.kind]] <= 0):
        raise ValueError(f"{what}: {g.kind} needs positive sizes, got size {list(s)}")
    if g.kind == "box":
        return trimesh.creation.box(extents=2 * s[:3])
    if g.kind == "sphere":
        return trimesh.creation.icosphere(SPHERE_SUBDIVISIONS, radius=s[0])
    if g.kind == "ellipsoid":
        m = trimesh.creation.icosphere(SPHERE_SUBDIVISIONS, radius=1.0)
        m.vertices *= s[:3]
        return m
    if g.kind == "cylinder":
        return trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=ROUND_SEGMENTS)
    return trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[ROUND_SEGMENTS, ROUND_SEGMENTS // 2])


def _geom_meshes(g: Geom, meshes: dict[str, MeshAsset], xml: Path, what: str) -> dict[str, trimesh.Trimesh]:
    """{sub-mesh name: mesh in the file's world frame} of one geom."""
    raw = _mesh_parts(meshes[g.mesh], xml) if g.kind == "mesh" else {"": _primitive_mesh(g, what)}
    for m in raw.values():
        m.apply_transform(g.transform)
    return raw


def _part_label(g: Geom, i: int) -> str:
    if g.name:
        return _slug(g.name)
    if g.mesh:
        stem = _slug(g.mesh)
        return stem[: -len("_vis")] if stem.endswith("_vis") and len(stem) > 4 else stem
    return f"{g.kind}_{i}"


def drop_specks(mesh: trimesh.Trimesh, what: str, notes: list[str]) -> trimesh.Trimesh:
    """The mesh without connected pieces of fewer than MIN_FACES faces (stray triangles of a scan: no solid
    can be made of them), noted; the rest unchanged."""
    m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=True)
    comps = trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(m.faces)), min_len=1)
    small = [c for c in comps if len(c) < MIN_FACES]
    if not small or len(small) == len(comps):
        return mesh
    keep = np.ones(len(m.faces), dtype=bool)
    for c in small:
        keep[c] = False
    notes.append(f"{what}: dropped {len(small)} loose speck(s) of {int((~keep).sum())} faces in all "
                 f"(fewer than {MIN_FACES} faces each, not a solid)")
    m.update_faces(keep)
    m.remove_unreferenced_vertices()
    return m


def collision_pieces(geoms: list[Geom], meshes: dict[str, MeshAsset], xml: Path,
                     notes: list[str]) -> list[np.ndarray]:
    """One convex piece (vertices, file world frame) per colliding geom; see the module doc."""
    out = []
    for i, g in enumerate(geoms):
        what = f"{xml}: collision geom {g.name or i} ({g.kind})"
        if g.kind == "mesh":
            m = trimesh.util.concatenate(list(_geom_meshes(g, meshes, xml, what).values()))
            hull = m.convex_hull
            if m.is_volume and hull.volume > CONVEX_WARN_RATIO * abs(m.volume):
                msg = (f"{what}: collides as its convex hull, {hull.volume / abs(m.volume):.1f} x the mesh's volume "
                       "(MuJoCo's rule): a cavity of the mesh is filled in the collision model")
                notes.append(msg)
                warnings.warn(msg, MeshImportWarning, stacklevel=3)
            out.append(np.asarray(hull.vertices, dtype=np.float64))
        else:
            m = _primitive_mesh(g, what)
            m.apply_transform(g.transform)
            out.append(np.asarray(m.vertices, dtype=np.float64))
    return out


def _is_convex(m: trimesh.Trimesh) -> bool:
    return m.is_volume and m.convex_hull.volume <= abs(m.volume) * (1 + 0.02)  # 2 %: tessellation, not a cavity


def _check_collision_box(mesh: trimesh.Trimesh, hulls: list[np.ndarray], xml: Path, notes: list[str]) -> None:
    pts = np.vstack(hulls)
    lo, hi = mesh.bounds
    off = np.maximum(np.abs(pts.min(0) - lo), np.abs(pts.max(0) - hi))
    tol = np.maximum(BOX_AGREEMENT_M, BOX_AGREEMENT_REL * mesh.extents)
    if np.any(off > tol):
        ax = int(np.argmax(off / tol))
        msg = (f"{xml}: the collision geoms' bounding box differs from the visual model's by {100 * off[ax]:.1f} cm "
               f"along {'xyz'[ax]} (visual {100 * mesh.extents[ax]:.1f} cm): do they describe the same object?")
        notes.append(msg)
        warnings.warn(msg, MeshImportWarning, stacklevel=3)


def check_mass_for_size(mass: float, extents: np.ndarray, what: str) -> str | None:
    """A warning text when mass / bounding-box volume is outside MASS_PER_BOX_VOLUME; None when plausible."""
    per_box = mass / float(np.prod(extents))
    lo, hi = MASS_PER_BOX_VOLUME
    if lo <= per_box <= hi:
        return None
    return (f"{what}: mass {1000 * mass:.4g} g for a {' x '.join(f'{100 * e:.1f}' for e in extents)} cm object "
            f"({per_box:.0f} kg per m^3 of its bounding box, plausible {lo:g}-{hi:g}): check the category's "
            "density, or pass --mass with the real mass")


def mjcf_object(path: str | Path, scale: float = 1.0) -> tuple[dict[str, trimesh.Trimesh], list[np.ndarray] | None, dict]:
    """({part: watertight solid, metres}, collision pieces or None for CoACD, info) of an object XML, in the
    XML's world frame times `scale`; not yet unioned or centred. `info`: where the collision model came
    from and what repair changed ("notes")."""
    path = Path(path)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale must be a positive finite number, got {scale}")
    geoms, meshes = read_mjcf(path)
    has_visual = any(g.visual_only for g in geoms)
    visual = [g for g in geoms if g.visual_only] if has_visual else geoms
    if has_visual and any(g.kind == "mesh" for g in visual):
        visual = [g for g in visual if g.kind == "mesh"]  # visual primitives are markers; the meshes are the object
    notes: list[str] = []
    parts: dict[str, trimesh.Trimesh] = {}
    for i, g in enumerate(visual):
        label = _part_label(g, i)
        subs = _geom_meshes(g, meshes, path, f"{path}: geom {label}")
        for sub, m in subs.items():
            name = _slug(f"{label}_{sub}") if sub and len(visual) > 1 else (_slug(sub) if sub else label)
            base, k = name, 2
            while name in parts:
                name, k = f"{base}_{k}", k + 1
            m.apply_scale(scale)
            what = f"{path} (part {name!r})"
            parts[name] = repair(drop_specks(m, what, notes), what, notes)
    if len(parts) == 1:  # one part is the object's "body" (as import_mesh names it), not its file's mesh name
        parts = {"body": next(iter(parts.values()))}
    colliding = [g for g in geoms if not g.visual_only] if has_visual else []
    if colliding:
        hulls = [h * scale for h in collision_pieces(colliding, meshes, path, notes)]
        source = f"the XML's {len(colliding)} collision geoms ({', '.join(sorted({g.kind for g in colliding}))})"
    elif not has_visual and all(_is_convex(m) for m in parts.values()):
        hulls = [np.asarray(m.convex_hull.vertices, dtype=np.float64) for m in parts.values()]
        source = f"the XML's {len(parts)} geoms, each convex"
    else:
        hulls, source = None, "coacd (the XML gives no separate convex collision geoms)"
    return parts, hulls, {"collision_source": source, "notes": notes}


def import_mjcf(path: str | Path, category: str, *, object_id: str | None = None, library: str | Path | None = None,
                scale: float = 1.0, density: float | None = None, mass: float | None = None,
                density_source: str | None = None, overwrite: bool = False, allow_pieces: bool = False,
                extra_meta: dict | None = None) -> str:
    """Import the object XML `path` into the library (`library`, default the user library); returns its id.
    `density_source` describes a given `density` in the entry (default "--density"); `extra_meta` is
    merged into its meta.json."""
    from mg_env.objects import CATEGORIES, PRIMITIVES
    from mg_env.objects import load_asset
    from mg_env.objects.library import library_root, write_library_object
    from mg_env.objects.procedural import assemble

    path = Path(path)
    check_mass_args(density, mass)
    oid = check_object_id(object_id) if object_id else f"{_slug(category)}_{_slug(path.stem)}"
    category = _slug(category)
    root = Path(library) if library is not None else library_root()
    if oid in PRIMITIVES or (oid.rpartition("_")[0] in CATEGORIES and oid.rpartition("_")[2].isdigit()):
        raise ValueError(f"id {oid!r} is reserved for a built-in object; pass --id")
    with entry_lock(root, oid):  # from the existence check to the write: one import of this id at a time
        if (root / oid / "meta.json").exists() and not overwrite:
            raise ValueError(f"{root / oid} already exists (use --overwrite or another --id)")
        parts, hulls, info = mjcf_object(path, scale)
        notes = info["notes"]
        names = list(parts)
        lo = np.min([m.bounds[0] for m in parts.values()], axis=0)
        hi = np.max([m.bounds[1] for m in parts.values()], axis=0)
        mesh, labels = assemble(parts, names, what=str(path))  # centres the union's bounding box at the origin
        shift = -(lo + hi) / 2
        size = float(mesh.extents.max())
        if not SIZE_RANGE[0] <= size <= SIZE_RANGE[1]:
            raise ValueError(f"{path}: object is {size:.4g} m across (the XML's scale times --scale {scale:g}); "
                             f"expected {SIZE_RANGE[0]}-{SIZE_RANGE[1]} m: pass --scale")
        if not SIZE_WARN[0] <= size <= SIZE_WARN[1]:
            warnings.warn(f"{path}: object is {100 * size:.1f} cm across, outside the {100 * SIZE_WARN[0]:g}-"
                          f"{100 * SIZE_WARN[1]:g} cm the hands can grasp", MeshImportWarning, stacklevel=2)
        if hulls is not None:
            hulls = [np.asarray(h + shift, dtype=np.float32) for h in hulls]
            _check_collision_box(mesh, hulls, path, notes)
        ps = pieces(mesh, labels, names)
        if len(ps) > 1:
            gaps = [p["gap_m"] for p in ps[1:] if p["gap_m"] is not None]
            msg = (f"{path}: the object falls apart into {len(ps)} disconnected pieces (the largest measured gap to the "
                   f"rest {1000 * max(gaps, default=0.0):.2f} mm)")
            if not allow_pieces:
                raise ValueError(msg + "; import it with --allow-pieces to keep them as one rigid object")
            notes.append(msg)
            warnings.warn(msg + " (imported anyway: --allow-pieces)", MeshImportWarning, stacklevel=2)
        dens, dens_source = resolve_density(category, density, mass, float(mesh.volume))
        if density is not None and density_source:
            dens_source = density_source
        total = dens * float(mesh.volume)
        msg = check_mass_for_size(total, mesh.extents, str(path))
        if msg:
            notes.append(msg)
            warnings.warn(msg, MeshImportWarning, stacklevel=2)
        meta = {
            "object_id": oid, "category": category, "part_names": names, "density": dens,
            "density_source": dens_source, "mass_kg": total, "source": "mjcf", "source_path": str(path.resolve()),
            "units": "m", "scale": float(scale), "up": "z", "n_faces": int(len(mesh.faces)),
            "volume_m3": float(mesh.volume), "extents_m": [float(x) for x in mesh.extents], "pieces": ps,
            "repairs": notes, "collision": {"method": "mjcf" if hulls is not None else "coacd",
                                            "source": info["collision_source"],
                                            "pieces": None if hulls is None else len(hulls)},
            **(extra_meta or {}),
        }
        write_library_object(root, oid, mesh, labels, meta, hulls=hulls)
        load_asset.cache_clear()  # this process must not go on with a replaced entry's old geometry
    return oid


def main(argv: list[str] | None = None) -> int:
    """`python -m dataset_tools.import_mjcf PATH.xml ...`; `import_mesh` hands an .xml PATH here with its argv."""
    ap = Parser(prog="python -m dataset_tools.import_mesh", description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="a MuJoCo object XML (MJCF)")
    ap.add_argument("--category", required=True, help="a category of mg_env.objects (its parts, density) or a new name")
    ap.add_argument("--scale", type=positive_float, default=1.0, help="extra factor after the XML's own scale")
    add_entry_arguments(ap)
    a = ap.parse_args(argv)
    from mg_env.objects.library import library_metas, library_root

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MeshImportWarning)
        oid = import_mjcf(a.path, a.category, object_id=a.object_id, library=a.library, scale=a.scale,
                          density=a.density, mass=a.mass, overwrite=a.overwrite, allow_pieces=a.allow_pieces)
    for w in caught:
        if issubclass(w.category, MeshImportWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    root = Path(a.library) if a.library is not None else library_root()
    meta = library_metas(root)[oid]
    print(summary(meta))
    print(f"  collision {meta['collision']['source']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
