"""Benchmark: how deep do a dataset's grasps start inside the object? Three measures.

    python bench/penetration.py DATASET [--out bench/results/mujoco_penetration_check.json]

1. PhysX, as the build stored it (`max_penetration`: the env's probe of the grasp as placed);
2. MuJoCo's probe of the same placement (`MujocoScene.probe_contacts`);
3. an independent LOWER BOUND of the true depth: the deepest sampled point of the hand's collision
   shapes inside one of the object's hulls (distance to the nearest hull face plane, scipy ConvexHull).
   A shape has to move at least that far to leave the hull, so a measure below it under-reports.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # dataset_tools, from a checkout (as bench/synth.py)
from mg_env.cli import Parser, about, run  # noqa: E402
from mg_env.datasets import load_dataset  # noqa: E402
from mg_env.engines.mujoco import MujocoScene  # noqa: E402
from mg_env.hands import HANDS  # noqa: E402
from mg_env.objects import load_asset  # noqa: E402

RNG = np.random.default_rng(0)


def solid_samples(geom, n: int = 4000) -> np.ndarray:
    """Points inside or on a collision shape, in its own frame (a mesh: its vertices)."""
    if geom.type == "box":
        return RNG.uniform(-1, 1, (n, 3)) * geom.size
    if geom.type == "mesh":
        return geom.mesh_vertices
    d = RNG.normal(size=(n, 3))
    d *= (geom.size[0] * RNG.uniform(0, 1, (n, 1)) ** (1 / 3)) / np.linalg.norm(d, axis=1, keepdims=True)
    if geom.type == "sphere":
        return d
    half = geom.size[1]  # capsule: a ball swept along z; cylinder: the same, clipped to its caps
    d[:, 2] += RNG.uniform(-half, half, n)
    if geom.type == "cylinder":
        d[:, 2] = np.clip(d[:, 2], -half, half)
    return d


def depth_lower_bound(spec, grasp, hull_planes: list[np.ndarray]) -> float:
    poses = spec.link_poses(grasp.to_matrix(), grasp.joints)
    best = 0.0
    for name, link in spec.tree.links.items():
        for geom in link.geoms:
            T = poses[name] @ geom.pose
            W = solid_samples(geom) @ T[:3, :3].T + T[:3, 3]
            for E in hull_planes:  # inside a hull: every plane value negative; depth = the smallest margin
                best = max(best, float((-(W @ E[:, :3].T + E[:, 3])).min(axis=1).max()))
    return best


def mujoco_probe(scene: MujocoScene, grasp) -> float:
    scene.reset()
    T = np.eye(4)
    T[:3, 3] = scene.object_origin
    scene.place_object()
    scene.set_hand(T @ grasp.to_matrix(), scene.spec.tree_qpos(grasp.joints))
    return max([0.0] + [-sep for _, sep, _ in scene.probe_contacts()])


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("dataset", help="a finished dataset folder")
    ap.add_argument("--out", default="bench/results/mujoco_penetration_check.json", help="figures file (JSON)")
    args = ap.parse_args(argv)
    with about("dataset"):
        ds = load_dataset(args.dataset)
    planes, scenes, rows = {}, {}, []
    for g in ds.grasps:
        spec = HANDS[g.hand]
        if g.object_id not in planes:
            planes[g.object_id] = [ConvexHull(h).equations for h in load_asset(g.object_id).collision_hulls]
        if (g.hand, g.object_id) not in scenes:
            scenes[g.hand, g.object_id] = MujocoScene(spec)
            scenes[g.hand, g.object_id].set_object(load_asset(g.object_id))
        rows.append((g.grasp_id, g.hand, 1000 * g.max_penetration, 1000 * mujoco_probe(scenes[g.hand, g.object_id], g.grasp),
                     1000 * depth_lower_bound(spec, g.grasp, planes[g.object_id])))
    A = np.array([r[2:] for r in rows])
    summary = {"n": len(rows),
               "physx_below_bound_by_0.1mm": int(np.sum(A[:, 0] < A[:, 2] - 0.1)),
               "mujoco_below_bound_by_0.1mm": int(np.sum(A[:, 1] < A[:, 2] - 0.1)),
               "physx_minus_bound_min_mm": float((A[:, 0] - A[:, 2]).min()),
               "bound_over_3mm": int(np.sum(A[:, 2] > 3.0)),
               "bound_over_3mm_and_mujoco_over_3mm": int(np.sum((A[:, 2] > 3.0) & (A[:, 1] > 3.0))),
               "median_mm": {h: dict(zip(("physx", "mujoco", "lower_bound"),
                                         np.median([r[2:] for r in rows if r[1] == h], axis=0).round(2).tolist()))
                             for h in sorted({r[1] for r in rows})}}
    with open(args.out, "w") as f:
        json.dump({"dataset": args.dataset, "summary": summary,
                   "columns": ["grasp_id", "hand", "physx_mm", "mujoco_mm", "lower_bound_mm"], "rows": rows}, f, indent=1)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
