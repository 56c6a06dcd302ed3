"""Shaded pictures of a grasp: the hand's geometry and the object's mesh, rasterised with OpenGL.

Headless and GPU-free: moderngl opens an EGL context without a display; on a machine without a
GPU, Mesa's llvmpipe rasterises on the CPU (about 0.05 s for a 480 x 480 view of a hand and an
object). Why moderngl and not pyrender or open3d: pyrender 0.1.45 pins PyOpenGL 3.1.0 and breaks
on numpy 2 (np.infty), and open3d's offscreen renderer took 6 s per frame here and sometimes hung.

What is drawn is what the simulation sees:
- the hand: every collision geom of every link of the `HandSpec` tree (boxes, capsules,
  spheres, cylinders, the model's mesh files; PhysX collides with the convex hull of a mesh
  file, the picture shows the file), posed with `HandSpec.link_poses` or recorded link poses;
- the object: `Asset.mesh`, each face coloured by its part (`Asset.face_parts`);
- contacts: the hand surface points within `mg_env.metrics.CONTACT_EPS` of the object (the
  points `mg_env.metrics` counts as contacts), as small spheres coloured by finger.

Coordinates are the object frame (+z up) unless poses say otherwise. The colour tables here are
the only ones: the matplotlib pictures (plots.py, objects.py) and the viewer's 3D view use them too.
"""
from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import trimesh
from PIL import Image, ImageDraw, ImageFont

from ..grasp import as_grasp
from ..hands import HandSpec
from ..hands.kinematics import Geom
from ..hands.surface import geom_mesh, hand_points

FINGER_RGB = {"thumb": "#d62728", "index": "#ff7f0e", "middle": "#2ca02c", "ring": "#1f77b4",
              "little": "#9467bd", "left": "#ff7f0e", "right": "#2ca02c", "palm": "#505050",
              "other": "#7f7f7f"}  # matplotlib's tab10
# Pastel part colours, so that saturated contact markers stand out on them.
PART_RGB = ("#a1c9f4", "#ffb482", "#8de5a1", "#ff9f9b", "#d0bbff", "#debb9b", "#fab0e4", "#cfcfcf")
HAND_RGB = "#8d939a"  # brushed-metal grey
FINGER_TINT = 0.45  # finger links: this much of the finger colour mixed into the grey
POINTS_RGB = "#b0b0b0"
BACKGROUND = (0.97, 0.97, 0.97)
CONTACT_MARKER_M = 0.003  # radius of a contact sphere: visible at hand scale, smaller than a fingertip
MAX_MARKERS_PER_LINK = 24  # contact points drawn per link (evenly subsampled): enough to show the patch
FOV_DEG = 30.0  # vertical field of view: little perspective distortion at hand scale
SMOOTH_DEG = 35.0  # corners whose vertex normal is within this angle of the face normal are smooth-shaded

# (name, elevation deg, azimuth deg) in the object frame
VIEWS = (("front", 20.0, -60.0), ("back", 20.0, 120.0), ("top", 80.0, -90.0))
SIDE = ("side", 15.0, 30.0)
GHOST_ALPHA = 0.45  # contact markers hidden behind the hand or object show through at this opacity


class RendererUnavailable(RuntimeError):
    """No OpenGL context could be made (no moderngl, no EGL, no Mesa); callers fall back."""


def rgb(colour: str | tuple) -> np.ndarray:
    """A "#rrggbb" string (or an RGB tuple in 0..1) as three float32 values in 0..1."""
    if isinstance(colour, str):
        return np.array([int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)], dtype=np.float32)
    return np.asarray(colour, dtype=np.float32)[:3]


# --- geometry --------------------------------------------------------------------------------
@dataclass
class Scene:
    """Triangles to draw, as one (n_corners, 9) float32 array: position, normal, colour per corner."""

    corners: list[np.ndarray] = field(default_factory=list)
    markers: list[np.ndarray] = field(default_factory=list)  # also drawn faintly where hidden
    legend: dict[str, str] = field(default_factory=dict)  # label -> hex colour, in drawing order

    def add(self, mesh: trimesh.Trimesh, colour, pose: np.ndarray | None = None, marker: bool = False) -> None:
        """Add a mesh; `colour` is one colour or one per face; markers show through what hides them."""
        if pose is not None:
            mesh = mesh.copy()
            mesh.apply_transform(pose)
        (self.markers if marker else self.corners).append(_corners(mesh, colour))

    def array(self, markers: bool | None = None) -> np.ndarray:
        """Corners of the meshes (markers=False), of the markers (True) or of both (None)."""
        parts = {False: self.corners, True: self.markers, None: self.corners + self.markers}[markers]
        return np.concatenate(parts) if parts else np.zeros((0, 9), np.float32)

    def bounds(self) -> np.ndarray:
        p = self.array()[:, :3]
        return np.stack([p.min(0), p.max(0)]) if len(p) else np.array([[-0.1] * 3, [0.1] * 3])


def _corners(mesh: trimesh.Trimesh, colour) -> np.ndarray:
    faces = np.asarray(mesh.faces)
    fn = np.asarray(mesh.face_normals, dtype=np.float32)
    vn = np.asarray(mesh.vertex_normals, dtype=np.float32)[faces]  # (F, 3, 3)
    smooth = np.einsum("fcj,fj->fc", vn, fn) > np.cos(np.radians(SMOOTH_DEG))
    normals = np.where(smooth[..., None], vn, fn[:, None, :])
    pos = np.asarray(mesh.vertices, dtype=np.float32)[faces]
    col = np.broadcast_to(np.asarray(colour, dtype=np.float32).reshape(-1, 1, 3), pos.shape)
    return np.concatenate([pos, normals, col], axis=2).reshape(-1, 9).astype(np.float32)


_VISUAL: dict[int, tuple[Geom, trimesh.Trimesh]] = {}


def _visual_mesh(g: Geom) -> trimesh.Trimesh:
    """A geom as a triangle mesh in its link frame (the mesh file itself for mesh geoms), cached."""
    hit = _VISUAL.get(id(g))
    if hit is None or hit[0] is not g:
        if g.type == "mesh":
            m = trimesh.load(g.mesh_path, force="mesh", process=False)
            m = trimesh.Trimesh(np.asarray(m.vertices) * g.size, m.faces, process=True)
            m.apply_transform(g.pose)
        else:
            m = geom_mesh(g)
        _VISUAL[id(g)] = hit = (g, m)
    return hit[1]


def finger_colour(finger: str) -> str:
    """The finger's colour; black for a finger name the table does not know (a registered hand's)."""
    return FINGER_RGB.get(finger, "#000000")


def link_colour(spec: HandSpec, link: str) -> np.ndarray:
    """Grey, tinted towards the link's finger colour (so fingers can be told apart by eye)."""
    finger = spec.finger_of_link(link)
    if finger in ("palm", "other"):
        return rgb(HAND_RGB)
    return (1 - FINGER_TINT) * rgb(HAND_RGB) + FINGER_TINT * rgb(finger_colour(finger))


def hand_link_meshes(spec: HandSpec, link_poses: dict[str, np.ndarray]) -> list[tuple[str, trimesh.Trimesh]]:
    """(link name, posed mesh) for every collision geom of the hand, at `link_poses`."""
    out = []
    for name, link in spec.tree.links.items():
        for g in link.geoms:
            m = _visual_mesh(g).copy()
            m.apply_transform(link_poses[name])
            out.append((name, m))
    return out


def add_hand(scene: Scene, spec: HandSpec, link_poses: dict[str, np.ndarray]) -> int:
    """The hand's collision geoms at `link_poses`, fingers tinted; returns the number of geoms drawn."""
    meshes = hand_link_meshes(spec, link_poses)
    for name, m in meshes:
        scene.add(m, link_colour(spec, name))
    return len(meshes)


def part_colour(part: int) -> str:
    """The colour of part number `part` (the table repeats past its end)."""
    return PART_RGB[part % len(PART_RGB)]


def face_colours(face_parts: np.ndarray) -> np.ndarray:
    """(F, 3) colours in 0..1: each face in its part's colour."""
    palette = np.stack([rgb(c) for c in PART_RGB])
    return palette[np.asarray(face_parts) % len(PART_RGB)]


def add_object(scene: Scene, asset, pose: np.ndarray | None = None) -> None:
    """The object's mesh, faces coloured by part; parts named in the legend."""
    scene.add(asset.mesh, face_colours(asset.face_parts), pose)
    for i, name in enumerate(asset.part_names):
        if np.any(np.asarray(asset.face_parts) == i):
            scene.legend[name.replace("_", " ")] = part_colour(i)


def _copies(mesh: trimesh.Trimesh, centres: np.ndarray) -> trimesh.Trimesh:
    """One mesh of copies of `mesh`, one centred at each point (markers drawn in one go)."""
    verts = (mesh.vertices[None] + np.asarray(centres)[:, None]).reshape(-1, 3)
    faces = (mesh.faces[None] + len(mesh.vertices) * np.arange(len(centres))[:, None, None]).reshape(-1, 3)
    return trimesh.Trimesh(verts, faces, process=False)


def add_points(scene: Scene, points: np.ndarray, colour=POINTS_RGB, radius: float = 0.0012,
               max_points: int = 3000) -> None:
    """A point cloud as small octahedra (when no mesh is at hand, e.g. an observation's points)."""
    p = np.asarray(points, dtype=np.float64)[:: max(1, len(points) // max_points)]
    scene.add(_copies(trimesh.creation.icosphere(subdivisions=0, radius=radius), p), rgb(colour))


def hand_cloud(spec: HandSpec, link_poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The hand's surface points at `link_poses` (those mg_env.metrics tests for contact) and the
    finger of each point."""
    hp = hand_points(spec)
    link_fingers = np.array([spec.finger_of_link(n) for n in hp.link_names])
    return hp.posed(link_poses), link_fingers[hp.link_index]


def contact_points(spec: HandSpec, link_poses: dict[str, np.ndarray], asset,
                   object_pose: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Hand surface points in contact with the object (mg_env.metrics' rule) and their fingers.

    Points are in the frame of `link_poses`; `object_pose` is the object's pose in that frame.
    """
    from ..metrics import CONTACT_EPS, object_query

    world, fingers = hand_cloud(spec, link_poses)
    link_index = hand_points(spec).link_index
    T = np.eye(4) if object_pose is None else np.asarray(object_pose, dtype=np.float64)
    local = (world - T[:3, 3]) @ T[:3, :3]
    sd = object_query(asset).signed_distance(local)
    hit = np.flatnonzero(sd < CONTACT_EPS)
    keep = []
    for k in np.unique(link_index[hit]):  # evenly subsample each link's contact patch
        idx = hit[link_index[hit] == k]
        keep.extend(idx[np.linspace(0, len(idx) - 1, min(len(idx), MAX_MARKERS_PER_LINK)).astype(int)])
    keep = np.asarray(keep, dtype=int)
    return world[keep], fingers[keep].tolist()


def add_contacts(scene: Scene, points: np.ndarray, fingers: list[str]) -> None:
    """A small sphere per contact point, coloured by finger; each touching finger in the legend."""
    ball = trimesh.creation.icosphere(subdivisions=1, radius=CONTACT_MARKER_M)
    for f in dict.fromkeys(fingers):
        sel = np.asarray(points)[np.asarray(fingers) == f]
        scene.add(_copies(ball, sel), rgb(finger_colour(f)), marker=True)
        scene.legend[f"{f} contact"] = finger_colour(f)


def grasp_scene(spec: HandSpec, grasp=None, asset=None, points: np.ndarray | None = None,
                link_poses: dict[str, np.ndarray] | None = None, object_pose: np.ndarray | None = None,
                contacts: bool = True) -> Scene:
    """Hand (at `grasp`: a `Grasp`, a grasp vector or a list; or at explicit `link_poses`) + object
    mesh (or `points`) + contacts."""
    grasp = None if grasp is None else as_grasp(grasp, spec)
    scene = Scene()
    if asset is not None:
        add_object(scene, asset, object_pose)
    elif points is not None:
        add_points(scene, points)
    if link_poses is None and grasp is not None:
        link_poses = spec.link_poses(grasp.to_matrix(), grasp.joints)
    if link_poses is not None:
        add_hand(scene, spec, link_poses)
        if contacts and asset is not None:
            add_contacts(scene, *contact_points(spec, link_poses, asset, object_pose))
    return scene


# --- camera ------------------------------------------------------------------------------------
def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    V = np.eye(4)
    V[0, :3], V[1, :3], V[2, :3] = s, u, -f
    V[:3, 3] = -V[:3, :3] @ eye
    return V


def perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    t = 1.0 / np.tan(np.radians(fov_deg) / 2)
    P = np.zeros((4, 4))
    P[0, 0], P[1, 1] = t / aspect, t
    P[2, 2], P[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
    P[3, 2] = -1.0
    return P


def camera(bounds: np.ndarray, elev: float, azim: float, aspect: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """View and projection matrices that frame `bounds` (2x3) from (elevation, azimuth) in degrees."""
    c = bounds.mean(0)
    r = max(float(np.linalg.norm(bounds[1] - bounds[0])) / 2, 1e-3)
    el, az = np.radians(elev), np.radians(azim)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    dist = r / np.sin(np.radians(FOV_DEG) / 2 * min(1.0, aspect)) * 1.02
    up = np.array([0.0, 0.0, 1.0]) if abs(elev) < 85 else -np.array([np.cos(az), np.sin(az), 0.0])
    return look_at(c + d * dist, c, up), perspective(FOV_DEG, aspect, dist - 1.5 * r, dist + 1.5 * r)


# --- OpenGL --------------------------------------------------------------------------------------
_VERTEX = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
in vec3 in_pos; in vec3 in_normal; in vec3 in_colour;
out vec3 v_normal; out vec3 v_pos; out vec3 v_colour;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_normal = mat3(view) * in_normal;
    v_pos = (view * vec4(in_pos, 1.0)).xyz;
    v_colour = in_colour;
}
"""
# Two directional lights fixed to the camera (key from upper left, fill from the right),
# ambient, and a little Blinn-Phong specular; both faces lit (mesh windings vary).
_FRAGMENT = """
#version 330
uniform float alpha;
in vec3 v_normal; in vec3 v_pos; in vec3 v_colour;
out vec4 f_colour;
void main() {
    vec3 n = normalize(v_normal);
    vec3 v = normalize(-v_pos);
    if (dot(n, v) < 0.0) n = -n;
    vec3 key = normalize(vec3(-0.4, 0.6, 0.7));
    vec3 fill = normalize(vec3(0.7, -0.2, 0.5));
    float diff = 0.75 * max(dot(n, key), 0.0) + 0.3 * max(dot(n, fill), 0.0);
    float spec = pow(max(dot(n, normalize(key + v)), 0.0), 40.0);
    f_colour = vec4(v_colour * (0.3 + diff) + 0.18 * spec, alpha);
}
"""


class _GL:
    """One EGL context and shader program per process (made on first use)."""

    def __init__(self):
        try:
            import moderngl
        except ImportError as e:
            raise RendererUnavailable(f"moderngl is not installed ({e})") from e
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # noqa: BLE001 - any EGL/driver failure means: no renderer here
            raise RendererUnavailable(f"no EGL OpenGL context ({type(e).__name__}: {e})") from e
        self.moderngl = moderngl
        self.prog = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.fbos: dict = {}

    def framebuffers(self, size: tuple[int, int]):
        if size not in self.fbos:
            ms = self.ctx.framebuffer(self.ctx.renderbuffer(size, samples=4),
                                      self.ctx.depth_renderbuffer(size, samples=4))
            out = self.ctx.framebuffer(self.ctx.renderbuffer(size))
            self.fbos[size] = (ms, out)
        return self.fbos[size]

    def _triangles(self, data: np.ndarray) -> None:
        if not len(data):
            return
        vbo = self.ctx.buffer(np.ascontiguousarray(data, dtype="f4").tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f", "in_pos", "in_normal", "in_colour")])
        vao.render(self.moderngl.TRIANGLES)
        vao.release()
        vbo.release()

    def draw(self, scene: "Scene", view: np.ndarray, proj: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Everything depth-tested, then the markers' hidden parts blended over (depth test '>')."""
        mgl, ctx = self.moderngl, self.ctx
        ms, out = self.framebuffers(size)
        ms.use()
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.BLEND)
        ctx.depth_func = "<"
        ms.clear(*BACKGROUND, 1.0)
        self.prog["mvp"].write((proj @ view).T.astype("f4").tobytes())
        self.prog["view"].write(view.T.astype("f4").tobytes())
        self.prog["alpha"].value = 1.0
        self._triangles(scene.array())
        markers = scene.array(markers=True)
        if len(markers):
            ctx.enable(mgl.BLEND)
            ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA
            ctx.depth_func = ">"
            self.prog["alpha"].value = GHOST_ALPHA
            self._triangles(markers)
            ctx.depth_func = "<"
            ctx.disable(mgl.BLEND)
        ctx.copy_framebuffer(out, ms)
        img = np.frombuffer(out.read(components=3), dtype=np.uint8).reshape(size[1], size[0], 3)
        return img[::-1].copy()  # OpenGL rows start at the bottom


_gl: _GL | None = None
_gl_error: RendererUnavailable | None = None
_gl_pid: int | None = None


def gl() -> _GL:
    """The process's renderer; raises RendererUnavailable (every time, cheaply) when there is none.

    MG_ENV_RENDERER=matplotlib forces the fallback (to test it, or on a broken driver). A forked
    child (vector envs, dataset workers) makes its own context: GL contexts do not survive fork.
    """
    global _gl, _gl_error, _gl_pid
    if os.environ.get("MG_ENV_RENDERER", "") == "matplotlib":
        raise RendererUnavailable("MG_ENV_RENDERER=matplotlib")
    if _gl_pid != os.getpid():
        _gl, _gl_error, _gl_pid = None, None, os.getpid()
    if _gl is None and _gl_error is None:
        try:
            _gl = _GL()
        except RendererUnavailable as e:
            _gl_error = e
    if _gl_error is not None:
        raise _gl_error
    return _gl


def available() -> bool:
    try:
        gl()
        return True
    except RendererUnavailable:
        return False


def render_view(scene: Scene, elev: float = 20.0, azim: float = -60.0, size: tuple[int, int] = (480, 480),
                bounds: np.ndarray | None = None) -> np.ndarray:
    """One view of `scene` as an (H, W, 3) uint8 image; `bounds` (2x3) fixes the framing."""
    view, proj = camera(scene.bounds() if bounds is None else bounds, elev, azim, size[0] / size[1])
    return gl().draw(scene, view, proj, size)


def views_for(spec: HandSpec, wrist: np.ndarray | None) -> tuple:
    """Front, back and top views; a third side view instead of the top when the hand comes from
    above (a top view would show only the back of the hand)."""
    if wrist is not None and (np.asarray(wrist)[:3, :3] @ np.asarray(spec.approach))[2] < -0.6:
        return VIEWS[:2] + (SIDE,)
    return VIEWS


# --- annotated pictures ----------------------------------------------------------------------
@lru_cache(maxsize=8)
def font(size: int = 14) -> ImageFont.ImageFont:
    try:
        return ImageFont.truetype("DejaVuSans.ttf", size)
    except OSError:
        return ImageFont.load_default(size=size)


def fit_text(draw: ImageDraw.ImageDraw, text: str, f, width: float) -> str:
    """`text`, cut with an ellipsis where it would be wider than `width` pixels."""
    if draw.textlength(text, font=f) <= width:
        return text
    while text and draw.textlength(text + "...", font=f) > width:
        text = text[:-1]
    return text.rstrip() + "..."


def annotate(img: np.ndarray, title: str = "", legend: dict[str, str] | None = None,
             caption: str = "", note: str = "", note_colour: tuple = (170, 30, 30)) -> np.ndarray:
    """Title (top left) and caption (top right, e.g. the view's name) on one line, the title cut
    short rather than the caption pushed onto a second line; a note on the lines below (wrapped;
    e.g. the outcome of a trial) and a colour legend (bottom left)."""
    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    fs = max(10, im.height // 36)
    f = font(fs)
    y = 6
    caption = fit_text(d, caption, f, im.width - 16)
    w = d.textlength(caption, font=f) if caption else 0.0
    if title:
        d.text((8, y), fit_text(d, title, f, im.width - 16 - (w + 16 if caption else 0)), fill=(30, 30, 30), font=f)
    if caption:
        d.text((im.width - w - 8, y), caption, fill=(30, 30, 30), font=f)
    if note:
        per_line = max(10, int((im.width - 16) / (0.55 * fs)))
        for line in textwrap.wrap(note, per_line):
            y += fs + 4
            d.text((8, y), line, fill=note_colour, font=f)
    y = im.height - 8 - (fs + 4) * len(legend or {})
    for label, colour in (legend or {}).items():
        d.rectangle([8, y + 2, 8 + fs, y + 2 + fs], fill=tuple(int(255 * c) for c in rgb(colour)))
        d.text((14 + fs, y), label, fill=(40, 40, 40), font=f)
        y += fs + 4
    return np.asarray(im)


def render_views(scene: Scene, views=VIEWS, size: tuple[int, int] = (480, 480), title: str = "") -> np.ndarray:
    """Several views side by side; the first carries the title and the legend."""
    tiles = []
    for k, (name, elev, azim) in enumerate(views):
        img = render_view(scene, elev, azim, size)
        tiles.append(annotate(img, title if k == 0 else "", scene.legend if k == 0 else None, caption=name))
    return np.concatenate(tiles, axis=1)


def save_png(img: np.ndarray, path) -> None:
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
