"""Object library: `load_asset(object_id)` and `list_objects(...)`."""
from __future__ import annotations

from functools import lru_cache

from .asset import Asset, PointCloud, N_POINTS
from .primitives import PRIMITIVES, primitive_asset


def list_objects(split: str | None = None, category: str | None = None) -> list[str]:
    """Object ids, optionally filtered by split ("train", "val", "test") and category."""
    ids = sorted(PRIMITIVES)
    if category is not None:
        ids = [i for i in ids if i.split("_")[0] == category]
    if split is not None:
        ids = [i for i in ids if split == "train"]  # primitives are all train objects
    return ids


@lru_cache(maxsize=256)
def load_asset(object_id: str) -> Asset:
    if object_id in PRIMITIVES:
        return primitive_asset(object_id)
    raise ValueError(f"unknown object {object_id!r}; known objects: {', '.join(list_objects())}")


__all__ = ["Asset", "PointCloud", "N_POINTS", "list_objects", "load_asset"]
