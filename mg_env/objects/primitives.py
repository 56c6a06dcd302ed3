"""A few primitive objects of graspable sizes: the smallest library the env needs.

Each entry is declarative: an id and a trimesh constructor. Primitives have one part, "body".
"""
from __future__ import annotations

import numpy as np
import trimesh

from .asset import Asset

PRIMITIVES: dict[str, callable] = {
    "cube_4cm": lambda: trimesh.creation.box(extents=(0.04, 0.04, 0.04)),
    "cube_6cm": lambda: trimesh.creation.box(extents=(0.06, 0.06, 0.06)),
    "cylinder_6x12cm": lambda: trimesh.creation.cylinder(radius=0.03, height=0.12, sections=48),
    "sphere_6cm": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.03),
}


def primitive_asset(object_id: str) -> Asset:
    mesh = PRIMITIVES[object_id]()
    category = object_id.split("_")[0]
    # Primitives are convex: one hull, the mesh itself.
    return Asset(
        object_id=object_id,
        category=category,
        mesh=mesh,
        face_parts=np.zeros(len(mesh.faces), dtype=np.int32),
        part_names=["body"],
        hulls=[np.asarray(mesh.vertices, dtype=np.float32)],
    )
