"""Plotly traces (plain JSON, drawn by plotly.js in the page) of a grasp: the same geometry and
colours as the shaded renders (mg_env.vis.render), so the interactive view and the pictures agree.

- object: one `mesh3d` per part present on the mesh;
- hand: one `mesh3d` per finger (and the palm), the collision geoms of its links merged;
- contacts: one `scatter3d` per touching finger (mg_env.metrics' contact rule).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import trimesh

from .. import render as R
from ...grasp import as_grasp
from ...hands import HandSpec

DECIMALS = 4  # 0.1 mm: below what the eye sees at hand scale, keeps pages small
LIGHTING = {"ambient": 0.45, "diffuse": 0.7, "specular": 0.15, "roughness": 0.6, "fresnel": 0.1}


def _hex(c) -> str:
    c = np.clip(np.asarray(c, dtype=float) * 255, 0, 255).round().astype(int)
    return "#%02x%02x%02x" % tuple(c)


def mesh_trace(mesh: trimesh.Trimesh, name: str, colour: str, group: str) -> dict:
    v = np.round(np.asarray(mesh.vertices, dtype=np.float64), DECIMALS)
    f = np.asarray(mesh.faces, dtype=np.int64)
    return {"type": "mesh3d", "name": name, "legendgroup": group, "showlegend": True, "color": colour,
            "x": v[:, 0].tolist(), "y": v[:, 1].tolist(), "z": v[:, 2].tolist(),
            "i": f[:, 0].tolist(), "j": f[:, 1].tolist(), "k": f[:, 2].tolist(),
            "flatshading": True, "lighting": LIGHTING, "hoverinfo": "name"}


def object_traces(asset) -> list[dict]:
    """One mesh3d per part of the asset (faces of that part), coloured as in the renders."""
    out = []
    parts = np.asarray(asset.face_parts)
    for i, name in enumerate(asset.part_names):
        sel = np.flatnonzero(parts == i)
        if len(sel) == 0:
            continue
        sub = asset.mesh.submesh([sel], append=True)
        out.append(mesh_trace(sub, name.replace("_", " "), R.part_colour(i), "object"))
    return out


def hand_traces(spec: HandSpec, link_poses: dict[str, np.ndarray]) -> list[dict]:
    """One mesh3d per finger (palm included), geoms of its links merged."""
    groups: OrderedDict[str, list] = OrderedDict()
    colours = {}
    for link, m in R.hand_link_meshes(spec, link_poses):
        f = spec.finger_of_link(link)
        groups.setdefault(f, []).append(m)
        colours.setdefault(f, _hex(R.link_colour(spec, link)))
    return [mesh_trace(trimesh.util.concatenate(ms), f"hand: {f}", colours[f], "hand") for f, ms in groups.items()]


def contact_traces(spec: HandSpec, link_poses: dict[str, np.ndarray], asset) -> list[dict]:
    pts, fingers = R.contact_points(spec, link_poses, asset)
    out = []
    for f in dict.fromkeys(fingers):
        p = np.round(pts[np.asarray(fingers) == f], DECIMALS)
        out.append({"type": "scatter3d", "mode": "markers", "name": f"{f} contact", "legendgroup": "contacts",
                    "x": p[:, 0].tolist(), "y": p[:, 1].tolist(), "z": p[:, 2].tolist(),
                    "marker": {"size": 4, "color": R.finger_colour(f)}, "hoverinfo": "name"})
    return out


def grasp_traces(spec: HandSpec, grasp, asset) -> list[dict]:
    """Hand and contact traces of `grasp` (a `Grasp`, a vector or a list; object frame); the object's
    traces are shared per object."""
    grasp = as_grasp(grasp, spec)
    poses = spec.link_poses(grasp.to_matrix(), grasp.joints)
    return hand_traces(spec, poses) + contact_traces(spec, poses, asset)


def _eye(elev: float, azim: float, dist: float = 2.0) -> dict:
    el, az = np.radians(elev), np.radians(azim)
    return {"x": dist * np.cos(el) * np.cos(az), "y": dist * np.cos(el) * np.sin(az), "z": dist * np.sin(el)}


LAYOUT = {
    "margin": {"l": 0, "r": 0, "t": 0, "b": 0}, "paper_bgcolor": "#f7f7f7",
    "legend": {"x": 0, "y": 1, "bgcolor": "rgba(255,255,255,0.6)"},
    "scene": {"aspectmode": "data", "xaxis": {"visible": False}, "yaxis": {"visible": False},
              "zaxis": {"visible": False}, "camera": {"eye": _eye(*R.VIEWS[0][1:])}},  # the renders' front view
}
