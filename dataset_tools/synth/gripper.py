"""Antipodal grasp sampling for the Panda gripper on an object mesh.

1. Sample surface points p1 with outward normals n1 (the asset's point cloud).
2. Closing direction d: a random direction within CONE rad of -n1 (inside the friction cone:
   atan(mu) = 45 deg for mu = 1); a ray from p1 along d meets the surface again at p2 with outward
   normal n2; keep the pair when angle(d, n2) <= CONE (the second contact is also inside its
   friction cone) and the width |p2 - p1| is within [MIN_WIDTH, 0.08 - WIDTH_MARGIN] m.
3. Gripper frame: panda_hand y = d (the finger axis), z = approach, drawn uniformly in the plane
   perpendicular to d; the finger pads' centre (DEPTH m along z from panda_hand, jittered) is put at
   the pair's midpoint; width = pair width + WIDTH_MARGIN.
4. Collision-free approach: the gripper's surface points (`hand_points`), fingers open, posed at
   N_APPROACH poses from the env's pre-grasp (backed off `pregrasp_distance`) to the grasp, must
   all lie outside the object (open3d signed distance > -COLLISION_TOL); at the grasp itself the
   fingers may touch (the fingers closed to the grasp width are checked with PAD_TOL).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.hands.surface import hand_points
from mg_env.metrics import object_query
from mg_env.physics import PhysicsConfig

CONE = np.deg2rad(20.0)
MIN_WIDTH = 0.005
MAX_WIDTH = 0.08
WIDTH_MARGIN = 0.006
DEPTH = (0.095, 0.105)  # m, panda_hand origin -> pad centre along the approach axis
N_APPROACH = 6
COLLISION_TOL = 0.001
PAD_TOL = 0.003
APPROACHES_PER_PAIR = 4


class AntipodalSampler:
    def __init__(self, physics: PhysicsConfig | None = None):
        self.spec = get_hand("panda")
        self.hp = hand_points(self.spec)
        self.pregrasp = (physics or PhysicsConfig()).pregrasp_distance

    def _hand_points(self, T: np.ndarray, width: float) -> np.ndarray:
        return self.hp.posed(self.spec.link_poses(T, [width]))

    def _collision_free(self, query, T: np.ndarray, width: float) -> bool:
        approach = T[:3, 2]
        clouds = []
        for s in np.linspace(1.0, 0.0, N_APPROACH):
            Ts = T.copy()
            Ts[:3, 3] -= approach * self.pregrasp * s
            clouds.append(self._hand_points(Ts, MAX_WIDTH))
        pts = np.concatenate(clouds).astype(np.float32)
        sd = query.signed_distance(pts)
        if sd.min() < -COLLISION_TOL:
            return False
        sd = query.signed_distance(self._hand_points(T, width))
        return bool(sd.min() >= -PAD_TOL)

    def sample(self, asset, n: int, rng: np.random.Generator, max_tries: int | None = None) -> list[Grasp]:
        import open3d as o3d

        query = object_query(asset)
        scene = query.scene
        pc = asset.point_cloud(2048, seed=0)
        tri_n = np.asarray(asset.mesh.face_normals)
        out: list[Grasp] = []
        tries = 0
        max_tries = max_tries or 50 * n
        while len(out) < n and tries < max_tries:
            m = 64
            tries += m
            i = rng.integers(len(pc.points), size=m)
            p1, n1 = pc.points[i].astype(np.float64), pc.normals[i].astype(np.float64)
            # random direction in the cone around -n1
            v = rng.normal(size=(m, 3))
            v -= np.sum(v * n1, 1, keepdims=True) * n1
            v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
            ang = rng.uniform(0, CONE, size=(m, 1))
            d = -n1 * np.cos(ang) + v * np.sin(ang)
            rays = np.concatenate([p1 + d * 1e-4, d], 1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))
            t = hit["t_hit"].numpy()
            prim = hit["primitive_ids"].numpy()
            for k in range(m):
                if not np.isfinite(t[k]) or len(out) >= n:
                    continue
                width = float(t[k])
                if not MIN_WIDTH <= width <= MAX_WIDTH - WIDTH_MARGIN:
                    continue
                n2 = tri_n[prim[k]]
                if np.arccos(np.clip(n2 @ d[k], -1, 1)) > CONE:
                    continue
                centre = p1[k] + d[k] * width / 2
                y = d[k]
                for _ in range(APPROACHES_PER_PAIR):
                    a = rng.normal(size=3)
                    a -= (a @ y) * y
                    z = a / (np.linalg.norm(a) + 1e-12)
                    x = np.cross(y, z)
                    T = np.eye(4)
                    T[:3, :3] = np.column_stack([x, y, z])
                    T[:3, 3] = centre - z * rng.uniform(*DEPTH)
                    w = min(MAX_WIDTH, width + WIDTH_MARGIN)
                    if self._collision_free(query, T, w):
                        out.append(Grasp("panda", T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec(), [w]))
                        break
        return out
