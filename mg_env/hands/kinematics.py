"""A hand's kinematic tree, read from the URDF or MJCF file that ships inside an installed package.

One tree feeds everything: the SAPIEN articulation (built shape by shape, collision only, so no
render device is ever needed), forward kinematics in numpy and torch, and hand surface points.
Nothing is copied from upstream: files are parsed where the package installed them.

Conventions
- `Joint.origin` is the child link frame in the parent link frame at q = 0.
- `Joint.axis` is expressed in the child frame (URDF convention; MJCF joints are converted).
- Capsules and cylinders have their axis along the geom's local z (URDF / MuJoCo convention).
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class Geom:
    """A collision primitive in its link frame."""

    type: str  # "box" | "sphere" | "capsule" | "cylinder" | "mesh"
    pose: np.ndarray  # 4x4 in the link frame
    size: np.ndarray  # box: half extents; sphere: (r,); capsule/cylinder: (r, half_length); mesh: scale (3,)
    mesh_path: str | None = None

    @cached_property
    def mesh_vertices(self) -> np.ndarray:
        """Vertices of a mesh geom (scaled, geom frame), read with trimesh."""
        import trimesh

        m = trimesh.load(self.mesh_path, force="mesh", process=False)
        return np.asarray(m.vertices, dtype=np.float64) * self.size


@dataclass
class Joint:
    name: str
    type: str  # "revolute" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: np.ndarray  # 4x4
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    lower: float = 0.0
    upper: float = 0.0


@dataclass
class Link:
    name: str
    geoms: list[Geom] = field(default_factory=list)
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.full(3, 1e-6))  # principal moments


@dataclass
class KinematicTree:
    root: str
    links: dict[str, Link]  # topological order (parents before children)
    joints: list[Joint]  # one incoming joint per non-root link, topological order

    @property
    def active_joints(self) -> list[Joint]:
        return [j for j in self.joints if j.type != "fixed"]

    @property
    def active_joint_names(self) -> list[str]:
        return [j.name for j in self.active_joints]

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    def link_poses(self, q: dict[str, float] | None = None, root_pose: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Reference forward kinematics in numpy: 4x4 pose of every link in the root's parent frame."""
        q = q or {}
        poses = {self.root: np.eye(4) if root_pose is None else np.asarray(root_pose, dtype=np.float64)}
        for j in self.joints:
            poses[j.child] = poses[j.parent] @ j.origin @ joint_transform(j, q.get(j.name, 0.0))
        return poses

    def fix_joints(self, values: dict[str, float]) -> "KinematicTree":
        """A copy where the named joints are fixed at the given values (e.g. Shadow's wrist)."""
        joints = []
        for j in self.joints:
            if j.name in values:
                origin = j.origin @ joint_transform(j, values[j.name])
                j = Joint(j.name, "fixed", j.parent, j.child, origin)
            joints.append(j)
        return KinematicTree(self.root, dict(self.links), joints)

    def subtree(self, new_root: str) -> "KinematicTree":
        """The tree below `new_root` (e.g. drop a forearm), with `new_root` as the floating base."""
        keep = {new_root}
        joints = []
        for j in self.joints:
            if j.parent in keep:
                keep.add(j.child)
                joints.append(j)
        links = {n: l for n, l in self.links.items() if n in keep}
        return KinematicTree(new_root, links, joints)


def joint_transform(j: Joint, q: float) -> np.ndarray:
    T = np.eye(4)
    if j.type == "revolute":
        T[:3, :3] = axis_angle_matrix(j.axis, q)
    elif j.type == "prismatic":
        T[:3, 3] = np.asarray(j.axis) * q
    return T


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation by `angle` about `axis` (normalised here; Rodrigues' formula in scalars): what
    Rotation.from_rotvec(axis * angle).as_matrix() gives (to ~1e-15) at a tenth of scipy's ~40 us a
    call, which forward kinematics pays once per joint, thousands of times in the agents' checks."""
    x, y, z = (float(v) for v in axis)
    n = math.sqrt(x * x + y * y + z * z)
    theta = float(angle) * n
    if abs(theta) < 1e-12:
        return np.eye(3)
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(theta), math.sin(theta)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def make_pose(xyz=(0, 0, 0), rot: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    if rot is not None:
        T[:3, :3] = rot
    return T


def _floats(s: str | None, default) -> np.ndarray:
    if s is None:
        return np.asarray(default, dtype=np.float64)
    return np.asarray([float(x) for x in s.split()], dtype=np.float64)


# --- URDF --------------------------------------------------------------------------------------
def load_urdf(path: str | Path) -> KinematicTree:
    """Parse links, collision geometry, inertia and joints of a URDF (visuals are ignored)."""
    path = Path(path)
    root = ET.parse(path).getroot()
    links: dict[str, Link] = {}
    for le in root.findall("link"):
        link = Link(le.get("name"))
        inert = le.find("inertial")
        if inert is not None:
            m = inert.find("mass")
            link.mass = float(m.get("value")) if m is not None else 0.0
            o = inert.find("origin")
            if o is not None:
                link.com = _floats(o.get("xyz"), [0, 0, 0])
            i = inert.find("inertia")
            if i is not None:
                link.inertia = np.array([float(i.get(k, 0.0)) for k in ("ixx", "iyy", "izz")])
        for ce in le.findall("collision"):
            g = _urdf_geom(ce, path.parent)
            if g is not None:
                link.geoms.append(g)
        links[link.name] = link
    joints: list[Joint] = []
    for je in root.findall("joint"):
        o = je.find("origin")
        xyz = _floats(o.get("xyz") if o is not None else None, [0, 0, 0])
        rpy = _floats(o.get("rpy") if o is not None else None, [0, 0, 0])
        origin = make_pose(xyz, Rotation.from_euler("xyz", rpy).as_matrix())
        jtype = je.get("type")
        jtype = {"continuous": "revolute"}.get(jtype, jtype)
        if jtype not in ("revolute", "prismatic", "fixed"):
            raise ValueError(f"{path.name}: joint {je.get('name')!r} has unsupported type {jtype!r}")
        axis = _floats(je.find("axis").get("xyz") if je.find("axis") is not None else None, [1, 0, 0])
        lim = je.find("limit")
        lower = float(lim.get("lower", 0.0)) if lim is not None else 0.0
        upper = float(lim.get("upper", 0.0)) if lim is not None else 0.0
        joints.append(
            Joint(je.get("name"), jtype, je.find("parent").get("link"), je.find("child").get("link"),
                  origin, axis / np.linalg.norm(axis), lower, upper)
        )
    return _toposort(links, joints)


def _urdf_geom(ce: ET.Element, base: Path) -> Geom | None:
    o = ce.find("origin")
    xyz = _floats(o.get("xyz") if o is not None else None, [0, 0, 0])
    rpy = _floats(o.get("rpy") if o is not None else None, [0, 0, 0])
    pose = make_pose(xyz, Rotation.from_euler("xyz", rpy).as_matrix())
    ge = ce.find("geometry")
    if ge.find("box") is not None:
        return Geom("box", pose, _floats(ge.find("box").get("size"), None) / 2)
    if ge.find("sphere") is not None:
        return Geom("sphere", pose, np.array([float(ge.find("sphere").get("radius"))]))
    if ge.find("cylinder") is not None:
        c = ge.find("cylinder")
        return Geom("cylinder", pose, np.array([float(c.get("radius")), float(c.get("length")) / 2]))
    if ge.find("mesh") is not None:
        m = ge.find("mesh")
        return Geom("mesh", pose, _floats(m.get("scale"), [1, 1, 1]), str(base / m.get("filename")))
    return None


def _toposort(links: dict[str, Link], joints: list[Joint]) -> KinematicTree:
    children = {j.child for j in joints}
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise ValueError(f"expected one root link, found {roots}")
    order, ordered_joints, frontier = [roots[0]], [], [roots[0]]
    while frontier:
        parent = frontier.pop(0)
        for j in joints:
            if j.parent == parent:
                ordered_joints.append(j)
                order.append(j.child)
                frontier.append(j.child)
    return KinematicTree(roots[0], {n: links[n] for n in order}, ordered_joints)


# --- MJCF --------------------------------------------------------------------------------------
def load_mjcf(path: str | Path, meshdir: str | Path | None = None, collision_only: bool = True,
              shared_files: tuple[str | Path, ...] = ()) -> KinematicTree:
    """Parse the body tree of an MJCF file into a `KinematicTree`.

    Supports what robot-hand files use: nested bodies with pos / quat / euler / axisangle, hinge
    and slide joints (at most one per body, at the body origin), geoms of type box / sphere /
    capsule / cylinder / mesh with pos / quat / euler / fromto, and default classes (geom and
    joint attributes, `childclass`). Angles are radians when `<compiler angle="radian"/>`; this
    reader takes radians, which is what the gymnasium-robotics hand files use. Geoms whose
    contype and conaffinity are both 0 are visual only and skipped when `collision_only`.
    `shared_files` are files whose `<default>` and `<asset>` sections apply (what a top-level
    model would `<include>`), read in order before `path`.
    """
    path = Path(path)
    root = ET.parse(path).getroot()
    meshdir = Path(meshdir) if meshdir else path.parent
    defaults, meshes = {}, {}
    for f in [*shared_files, path]:
        r = ET.parse(f).getroot()
        defaults.update(_mjcf_defaults(r))
        meshes.update({m.get("name"): m for m in r.iter("mesh") if m.get("file")})

    links: dict[str, Link] = {}
    joints: list[Joint] = []
    worldbody = root.find("worldbody") if root.find("worldbody") is not None else root

    def attrs(el: ET.Element, kind: str, cls: str | None) -> dict:
        merged = dict(defaults.get((None, kind), {}))
        c = el.get("class", cls)
        for chain_cls in _class_chain(defaults, c):
            merged.update(defaults.get((chain_cls, kind), {}))
        merged.update(el.attrib)
        return merged

    def visit(body: ET.Element, parent: str | None, cls: str | None) -> None:
        name = body.get("name")
        cls = body.get("childclass", cls)
        origin = make_pose(_floats(body.get("pos"), [0, 0, 0]), _mjcf_rot(body.attrib))
        link = Link(name)
        inert = body.find("inertial")
        if inert is not None:
            link.mass = float(inert.get("mass", 0.0))
            link.com = _floats(inert.get("pos"), [0, 0, 0])
            if inert.get("diaginertia"):
                link.inertia = _floats(inert.get("diaginertia"), None)
        for ge in body.findall("geom"):
            a = attrs(ge, "geom", cls)
            if collision_only and a.get("contype", "1") == "0" and a.get("conaffinity", "1") == "0":
                continue
            g = _mjcf_geom(a, meshes, meshdir)
            if g is not None:
                link.geoms.append(g)
        links[name] = link
        if parent is not None:
            jes = body.findall("joint")
            if len(jes) > 1:
                raise ValueError(f"{path.name}: body {name!r} has {len(jes)} joints; one is supported")
            if jes:
                a = attrs(jes[0], "joint", cls)
                jtype = {"hinge": "revolute", "slide": "prismatic"}[a.get("type", "hinge")]
                lo, hi = _floats(a.get("range"), [0, 0])
                axis = _floats(a.get("axis"), [0, 0, 1])
                joints.append(Joint(a["name"], jtype, parent, name, origin, axis / np.linalg.norm(axis), lo, hi))
            else:
                joints.append(Joint(f"{name}_fixed", "fixed", parent, name, origin))
        for child in body.findall("body"):
            visit(child, name, cls)

    for top in worldbody.findall("body"):
        visit(top, None, None)
    return _toposort(links, joints)


def _mjcf_defaults(root: ET.Element) -> dict:
    """(class, element kind) -> attributes, plus a parent map under the key ('__parent__', class)."""
    out: dict = {}

    def walk(d: ET.Element, parent_cls: str | None) -> None:
        cls = d.get("class")
        out[("__parent__", cls)] = parent_cls
        for child in d:
            if child.tag == "default":
                walk(child, cls)
            else:
                out[(cls, child.tag)] = dict(child.attrib)

    for d in root.findall("default"):
        walk(d, None)
    return out


def _class_chain(defaults: dict, cls: str | None) -> list[str]:
    chain = []
    while cls is not None:
        chain.insert(0, cls)
        cls = defaults.get(("__parent__", cls))
    return chain


def _mjcf_rot(a: dict) -> np.ndarray:
    if "quat" in a:
        w, x, y, z = _floats(a["quat"], None)
        return Rotation.from_quat([x, y, z, w]).as_matrix()
    if "euler" in a:  # MuJoCo default eulerseq "xyz" is intrinsic
        return Rotation.from_euler("XYZ", _floats(a["euler"], None)).as_matrix()
    if "axisangle" in a:
        v = _floats(a["axisangle"], None)
        return Rotation.from_rotvec(v[:3] / np.linalg.norm(v[:3]) * v[3]).as_matrix()
    return np.eye(3)


def _mjcf_geom(a: dict, meshes: dict, meshdir: Path) -> Geom | None:
    gtype = a.get("type", "sphere")
    size = _floats(a.get("size"), [0, 0, 0])
    if "fromto" in a:
        p0, p1 = np.split(_floats(a["fromto"], None), 2)
        d = p1 - p0
        half = np.linalg.norm(d) / 2
        z = d / (2 * half)
        rot = Rotation.align_vectors([z], [[0, 0, 1]])[0].as_matrix()
        pose = make_pose((p0 + p1) / 2, rot)
        size = np.array([size[0], half])
    else:
        pose = make_pose(_floats(a.get("pos"), [0, 0, 0]), _mjcf_rot(a))
    if gtype == "box":
        return Geom("box", pose, size[:3])
    if gtype == "sphere":
        return Geom("sphere", pose, size[:1])
    if gtype in ("capsule", "cylinder"):
        return Geom(gtype, pose, size[:2])
    if gtype == "mesh":
        m = meshes.get(a.get("mesh"))
        if m is None:
            return None
        return Geom("mesh", pose, _floats(m.get("scale"), [1, 1, 1]), str(meshdir / Path(m.get("file")).name))
    return None
