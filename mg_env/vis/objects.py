"""Pictures of assets: faces coloured by part, with a legend of part names (matplotlib, Agg).

The part colours are the shaded renders' (`render.part_colour`), so an asset looks the same here and
in a grasp picture.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.patches import Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from .plots import new_figure, set_cube_limits
from .render import face_colours, part_colour


def _draw(ax, asset, elev: float = 20.0, azim: float = -60.0) -> None:
    mesh = asset.mesh
    tris = np.asarray(mesh.triangles)
    colors = face_colours(asset.face_parts)
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.45 + 0.55 * np.clip(np.asarray(mesh.face_normals) @ light, 0, 1)
    ax.add_collection3d(Poly3DCollection(tris, facecolors=colors * shade[:, None], edgecolors="none"))
    set_cube_limits(ax, *mesh.bounds)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    ax.set_title(f"{asset.object_id}\n{(mesh.extents * 100).round(1)} cm, {asset.mass * 1000:.0f} g", fontsize=8)
    handles = [Patch(color=part_colour(i), label=n) for i, n in enumerate(asset.part_names)]
    ax.legend(handles=handles, loc="lower left", fontsize=7, frameon=False)


def plot_asset(asset, path: str | Path, elev: float = 20.0, azim: float = -60.0) -> Path:
    """Render `asset` to a PNG at `path`, parts coloured, legend of part names."""
    return plot_assets([asset], path, cols=1, size=4.0, dpi=100, elev=elev, azim=azim)


def plot_assets(assets: list, path: str | Path, cols: int = 4, size: float = 3.0, dpi: int = 90,
                elev: float = 20.0, azim: float = -60.0) -> Path:
    """A grid of several assets in one PNG (contact sheet)."""
    rows = (len(assets) + cols - 1) // cols
    fig = new_figure(figsize=(size * cols, size * rows), dpi=dpi)
    for i, a in enumerate(assets):
        _draw(fig.add_subplot(rows, cols, i + 1, projection="3d"), a, elev, azim)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
