"""Shared part builders for the procedural object categories.

Every builder returns one closed, watertight, outward-oriented `trimesh.Trimesh` in metres.
The categories (categories.py) are short declarations that only combine these builders:

* `lathe(profile)`            - revolve an (r, z) profile about +z (bodies, bowls, glasses, caps)
* `shell_profile(outer, ...)` - turn an outer (r, z) curve into a hollow-vessel lathe profile
* `tube(path, radius)`        - sweep a circle / ellipse along a 3D polyline (handles, spouts)
* `arc(...)`                  - points on an elliptic arc, the usual path for `tube`
* `prism(polygon, thickness)` - extrude a convex 2D polygon (blades, triggers)
* `box`, `cylinder`, `ring`   - the obvious solids
* `placed(mesh, ...)`         - rotate then translate a part into place
"""
from __future__ import annotations

import numpy as np
import trimesh

SECTIONS = 40  # angular resolution of revolved parts: keeps whole objects at ~1-5k faces


def _oriented(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def lathe(profile, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Solid of revolution of a closed profile [(r, z), ...] whose first and last points lie on the axis."""
    p = np.asarray(profile, dtype=np.float64).copy()
    p[0, 0] = 0.0
    p[-1, 0] = 0.0
    if np.any(p[:, 0] < 0):
        raise ValueError("lathe profile radii must be >= 0")
    return _oriented(trimesh.creation.revolve(p, sections=int(sections)))


def shell_profile(outer, wall: float, bottom: float):
    """Hollow vessel: `outer` is [(r, z), ...] from the bottom centre (r=0) up to the lip.

    The inner surface is the outer one moved inwards by `wall` (radially) and the floor is
    `bottom` thick; the returned profile goes up the outside, over the lip, down the inside,
    and ends on the axis at the top of the floor, ready for `lathe`.
    """
    outer = np.asarray(outer, dtype=np.float64)
    z0 = outer[0, 1]
    inner = []
    for r, z in outer[::-1]:
        if z <= z0 + bottom:
            break
        inner.append((max(r - wall, 1e-4), z))
    inner.append((max(inner[-1][0] if inner else 0.0, 1e-4), z0 + bottom))
    inner.append((0.0, z0 + bottom))
    return np.vstack([outer, np.asarray(inner)])


def arc(center, rx: float, rz: float, a0: float, a1: float, n: int = 20, plane: str = "xz") -> np.ndarray:
    """Points on an elliptic arc (angles in degrees) in the `plane` ("xz" or "xy") about `center`."""
    a = np.radians(np.linspace(a0, a1, int(n)))
    u, v = rx * np.cos(a), rz * np.sin(a)
    pts = np.zeros((len(a), 3))
    if plane == "xz":
        pts[:, 0], pts[:, 2] = u, v
    elif plane == "xy":
        pts[:, 0], pts[:, 1] = u, v
    else:
        raise ValueError(plane)
    return pts + np.asarray(center, dtype=np.float64)


def tube(path, radius, sections: int = 16, aspect: float = 1.0, up=(0.0, 1.0, 0.0)) -> trimesh.Trimesh:
    """Sweep a circle (or an ellipse, `aspect` = second / first semi-axis) along a polyline, capped.

    `radius` is a scalar or one radius per path point (tapers). The first semi-axis follows the
    component of `up` perpendicular to the path (rotation-minimising frames after the first point).
    """
    P = np.asarray(path, dtype=np.float64)
    n = len(P)
    R = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    N = np.zeros_like(P)
    u = np.asarray(up, dtype=np.float64)
    u = u - T[0] * (u @ T[0])
    if np.linalg.norm(u) < 1e-9:
        u = np.cross(T[0], [1.0, 0.0, 0.0] if abs(T[0][0]) < 0.9 else [0.0, 0.0, 1.0])
    N[0] = u / np.linalg.norm(u)
    for i in range(1, n):
        v = N[i - 1] - T[i] * (N[i - 1] @ T[i])
        N[i] = v / np.linalg.norm(v)
    B = np.cross(T, N)
    th = np.linspace(0.0, 2 * np.pi, int(sections), endpoint=False)
    c, s = np.cos(th), np.sin(th) * aspect
    ring = P[:, None, :] + R[:, None, None] * (c[None, :, None] * N[:, None, :] + s[None, :, None] * B[:, None, :])
    verts = np.vstack([ring.reshape(-1, 3), P[0], P[-1]])
    k = int(sections)
    faces = []
    for i in range(n - 1):
        for j in range(k):
            a, b = i * k + j, i * k + (j + 1) % k
            faces += [[a, b, b + k], [a, b + k, a + k]]
    c0, c1 = n * k, n * k + 1
    for j in range(k):
        faces.append([c0, (j + 1) % k, j])
        faces.append([c1, (n - 1) * k + j, (n - 1) * k + (j + 1) % k])
    return _oriented(trimesh.Trimesh(verts, np.asarray(faces), process=True))


def prism(polygon, thickness: float) -> trimesh.Trimesh:
    """Extrude the convex hull of a polygon [(x, y), ...] by `thickness` along z, centred at z=0."""
    from scipy.spatial import ConvexHull

    q = np.asarray(polygon, dtype=np.float64)
    q = q[ConvexHull(q).vertices]  # counter-clockwise, convex: safe to fan-triangulate
    m = len(q)
    lo = np.column_stack([q, np.full(m, -thickness / 2)])
    hi = np.column_stack([q, np.full(m, thickness / 2)])
    verts = np.vstack([lo, hi])
    faces = []
    for j in range(1, m - 1):
        faces.append([0, j + 1, j])
        faces.append([m, m + j, m + j + 1])
    for j in range(m):
        a, b = j, (j + 1) % m
        faces += [[a, b, b + m], [a, b + m, a + m]]
    return _oriented(trimesh.Trimesh(verts, np.asarray(faces), process=True))


def box(extents, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64))
    m.apply_translation(center)
    return m


def cylinder(radius: float, height: float, center=(0.0, 0.0, 0.0), axis: str = "z", sections: int = SECTIONS):
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=int(sections))
    return placed(m, rot=_AXIS_ROT[axis], t=center)


def ring(major: float, minor: float, z: float = 0.0, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Torus about the z axis at height z (rims, lips)."""
    m = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=int(sections), minor_sections=12)
    m.apply_translation((0.0, 0.0, z))
    return _oriented(m)


_AXIS_ROT = {"z": None, "x": ("y", 90.0), "y": ("x", -90.0)}


def placed(mesh: trimesh.Trimesh, rot=None, t=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Rotate by `rot` = (axis name, degrees) or a list of them (applied in order), then translate."""
    mesh = mesh.copy()
    rots = [] if rot is None else ([rot] if isinstance(rot[0], str) else list(rot))
    for ax, deg in rots:
        vec = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[ax]
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.radians(deg), vec))
    mesh.apply_translation(t)
    return mesh


def loop_handle(x_lo: float, x_hi: float, z_lo: float, z_hi: float, reach: float, radius: float,
                side: float = 1.0, aspect: float = 1.0, n: int = 20) -> trimesh.Trimesh:
    """A D-shaped handle in the xz plane joining a vessel wall at (x_lo, z_lo) and (x_hi, z_hi).

    `x_lo` / `x_hi` are points inside the wall (e.g. outer radius minus half the wall) at the two
    attachment heights; the handle bulges `reach` beyond the wall on the `side` (+1: +x, -1: -x).
    Both ends leave the wall horizontally, so the end caps stay buried in the wall.
    """
    cx = max(x_lo, x_hi)
    cz, rz = (z_lo + z_hi) / 2, (z_hi - z_lo) / 2
    pts = list(arc((cx, 0.0, cz), reach, rz, -90.0, 90.0, n=n))
    if cx - x_lo > 1e-4:
        pts.insert(0, np.array([x_lo, 0.0, z_lo]))
    if cx - x_hi > 1e-4:
        pts.append(np.array([x_hi, 0.0, z_hi]))
    P = np.asarray(pts)
    P[:, 0] *= side
    return tube(P, radius, aspect=aspect, up=(0.0, 1.0, 0.0))


def bezier(p0, p1, p2, n: int = 16) -> np.ndarray:
    """Points on a quadratic Bezier curve (spouts, bent handles)."""
    t = np.linspace(0.0, 1.0, int(n))[:, None]
    p0, p1, p2 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2))
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
