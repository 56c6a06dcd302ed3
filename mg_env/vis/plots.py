"""Headless pictures of a grasp: `save_grasp_png` and `render_grasp_rgb` (what `env.render()` returns).

Both draw shaded renders (mg_env.vis.render: the hand's geometry and the object's mesh, parts
coloured, contacts marked by finger) when an OpenGL context can be made, and otherwise fall back,
with a one-line warning, to the matplotlib picture below: hand surface points coloured by finger
over the object cloud, in the renders' colours. Figures are drawn on matplotlib's Agg canvas
directly (no pyplot, no global backend change), so they need no display and leave notebooks'
inline backend alone.

A grasp may be given as a `Grasp`, a grasp vector or a plain list (e.g. `info["closed_grasp"]`,
the hand as the simulation closed it), so what `env.step` returns can be drawn as it is.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..grasp import Grasp, as_grasp
from ..hands import HandSpec
from . import render as R


GraspLike = Grasp | np.ndarray | list | tuple | None


def to_grasp(spec: HandSpec, grasp: GraspLike) -> Grasp | None:
    """`grasp` as a `Grasp` of `spec`'s hand (None stays None): vectors and lists, such as
    info["closed_grasp"], are converted; a wrong length or another hand's grasp is a ValueError."""
    return None if grasp is None else as_grasp(grasp, spec)


def new_figure(figsize=(5, 5), dpi=100) -> Figure:
    """A figure on its own Agg canvas (no pyplot state, no display)."""
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def set_cube_limits(ax, lo: np.ndarray, hi: np.ndarray) -> None:
    """The same scale on the three axes of a 3D axis: the cube around the box lo..hi."""
    c, r = (hi + lo) / 2, (hi - lo).max() / 2 + 1e-3
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


def plot_grasp(spec: HandSpec, grasp: GraspLike, points: np.ndarray | None, title: str = "",
               ax=None, max_object_points: int = 3000):
    """Draw one grasp into a 3D matplotlib axis (made if `ax` is None); returns the figure."""
    grasp = to_grasp(spec, grasp)
    fig = None
    if ax is None:
        fig = new_figure()
        ax = fig.add_subplot(projection="3d")
    cloud = []
    if points is not None:
        step = max(1, len(points) // max_object_points)
        p = np.asarray(points)[::step]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.5, c=R.POINTS_RGB, alpha=0.5, label="object")
        cloud.append(p)
    if grasp is not None:
        h, fingers = R.hand_cloud(spec, spec.link_poses(grasp.to_matrix(), grasp.joints))
        for f in dict.fromkeys(fingers):
            sel = fingers == f
            ax.scatter(h[sel, 0], h[sel, 1], h[sel, 2], s=1.5, c=R.finger_colour(f), label=f)
        cloud.append(h)
    if cloud:
        allp = np.concatenate(cloud)
        set_cube_limits(ax, allp.min(0), allp.max(0))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=6, markerscale=4)
    return fig if fig is not None else ax.figure


VIEWS = (R.VIEWS[0], R.VIEWS[2])  # the fallback's two views: the renders' front and top


_warned = False


def _shaded() -> bool:
    """Whether mg_env.vis.render can draw here (warns once per process when it cannot)."""
    global _warned
    try:
        R.gl()
        return True
    except R.RendererUnavailable as e:
        if not _warned:
            warnings.warn(f"mg_env.vis.plots: no shaded renderer ({e}); drawing matplotlib point pictures instead",
                          RuntimeWarning, stacklevel=3)
            _warned = True
        return False


def save_grasp_png(spec: HandSpec, grasp: GraspLike, points: np.ndarray | None, path: str | Path,
                   title: str = "", asset=None) -> Path:
    """Three shaded views of the grasp side by side (object mesh when `asset` is given, else the
    points), as a PNG; two matplotlib views when no renderer is available."""
    grasp = to_grasp(spec, grasp)
    path = Path(path)
    if _shaded():
        scene = R.grasp_scene(spec, grasp, asset=asset, points=points)
        wrist = grasp.to_matrix() if grasp is not None else None
        R.save_png(R.render_views(scene, R.views_for(spec, wrist), title=title), path)
        return path
    return save_grasp_png_matplotlib(spec, grasp, points, path, title)


def save_grasp_png_matplotlib(spec: HandSpec, grasp: GraspLike, points: np.ndarray | None,
                              path: str | Path, title: str = "") -> Path:
    """Two views of the grasp side by side, as a PNG (points, matplotlib)."""
    grasp = to_grasp(spec, grasp)
    fig = new_figure(figsize=(10, 5))
    for k, (_, elev, azim) in enumerate(VIEWS):
        ax = fig.add_subplot(1, len(VIEWS), k + 1, projection="3d")
        plot_grasp(spec, grasp, points, f"{title} (elev {elev}, azim {azim})", ax=ax)
        ax.view_init(elev=elev, azim=azim)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def render_grasp_rgb(spec: HandSpec, grasp: GraspLike, points: np.ndarray | None, asset=None,
                     size: tuple[int, int] = (480, 480), labels: bool = True) -> np.ndarray:
    """The grasp picture as an (H, W, 3) uint8 array (what `env.render()` returns): one shaded
    front view (with title and legend unless `labels=False`), or the matplotlib picture when no
    renderer is available."""
    grasp = to_grasp(spec, grasp)
    if _shaded():
        scene = R.grasp_scene(spec, grasp, asset=asset, points=points)
        _, elev, azim = R.views_for(spec, grasp.to_matrix() if grasp is not None else None)[0]
        img = R.render_view(scene, elev, azim, size)
        return R.annotate(img, spec.title, scene.legend) if labels else img
    fig = plot_grasp(spec, grasp, points, title=spec.title)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
