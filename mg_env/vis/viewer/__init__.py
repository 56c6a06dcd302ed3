"""Grasp viewer: a static, offline HTML site of a dataset's grasps or an evaluation's records.

    python -m mg_env.vis.viewer DATASET_OR_RESULTS [MORE ...] --out site/

Opens from disk with no network (plotly.js ships in the folder). A gallery per object and hand
(shaded thumbnails) with filters (source, hand, category, success, instruction level); each grasp
has its own page: an interactive 3D view (plotly mesh3d: rotate, zoom) of the hand's collision
geometry and the object's parts with the contacts, three shaded views, the instruction or
conversation, the contact text, metrics and the verdict: the stored one, labelled with the machine
that judged it, and with --animate the viewer's own re-simulation (then the page's badge).
Sources and the minimal record format: mg_env/vis/viewer/entries.py.
"""
from __future__ import annotations

from pathlib import Path

from .entries import Entry, load_entries, pick
from .site import write_site


def build_site(sources: list[str | Path], out: str | Path, per_group: int = 4, limit: int = 200,
               seed: int = 0, progress: bool = True, animate: int = 0) -> Path:
    """Read every source, pick at most `per_group` grasps per (source, object, hand) and `limit` in
    all (round robin over sources, hands and objects), and write the site into `out`; returns the
    path of index.html. `animate`: that many grasps (failures first) are re-simulated and their
    trial shown as an animation."""
    entries: list[Entry] = []
    for s in sources:
        entries += load_entries(s)
    if not entries:
        raise ValueError(f"no grasps in {[str(s) for s in sources]}")
    if per_group < 1 or limit < 1 or animate < 0:
        raise ValueError(f"per_group and limit must be >= 1 and animate >= 0, got {per_group}, {limit}, {animate}")
    return write_site(pick(entries, per_group, limit, seed), out, [str(s) for s in sources], progress, animate)


__all__ = ["Entry", "build_site", "load_entries"]
