"""Antipodal grasp sampling for parallel-jaw grippers (any `HandSpec` with one width joint and two
fingers; the Panda gripper is one), vectorised, part-aware.

1. Surface points p1 with outward normals n1 (the asset's point cloud), drawn round robin over the
   object's parts so that every part gets its share.
2. Closing direction d: a random direction within CONE rad of -n1 (inside the friction cone:
   atan(mu) = 45 deg for mu = 1); a ray from p1 along d meets the surface again at p2 with outward
   normal n2; keep the pair when angle(d, n2) <= CONE (the second contact is also inside its
   friction cone) and the width |p2 - p1| is within [MIN_WIDTH, max_width - WIDTH_MARGIN].
3. Gripper frame: finger axis = d, approach drawn uniformly in the plane perpendicular to d; the
   pads' centre (a depth drawn from the pads' extent along the approach axis) at the pair's
   midpoint; opening = pair width + WIDTH_MARGIN.
4. Collision-free approach: the gripper's surface points (`hand_points`), fingers open, posed at
   N_APPROACH poses from the env's pre-grasp (backed off `pregrasp_distance`) to the grasp, must
   all lie outside the object (signed distance > -COLLISION_TOL); at the grasp itself the fingers
   closed to the grasp opening are checked with PAD_TOL. The signed distance comes from a coarse
   grid (GRID_SPACING, the optimiser's `ObjectField`); where the grid's verdict is within GRID_TRUST of the tolerance the
   exact distance decides (open3d distance, hull planes for the sign).

The gripper's geometry is derived from its spec (`GripperGeometry`): finger axis, pad depth range
and the opening at each width value, from the collision geometry at the joint limits.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from mg_env.grasp import Grasp
from mg_env.hands import HandSpec, get_hand
from mg_env.hands.surface import hand_points
from mg_env.metrics import object_query
from mg_env.physics import PhysicsConfig

CONE = np.deg2rad(20.0)
MIN_WIDTH = 0.005
MAX_WIDTH = 0.08  # the Panda's opening (m); other grippers: GripperGeometry.max_opening
WIDTH_MARGIN = 0.006
N_APPROACH = 6
COLLISION_TOL = 0.001
PAD_TOL = 0.0015  # m: half the judge's 3 mm initial-penetration limit (its PhysX probe and this grid differ by ~1 mm)
APPROACHES_PER_PAIR = 4
RAYS_PER_GRASP = 8  # rays per grasp still wanted in a vectorised round (about 1 in 3 gives a grasp) ...
RAYS_PER_ROUND = (16, 256)  # ... within these bounds
SWEEP_POINTS = 512  # hand points checked on the approach (all 2048 at the grasp pose)
GRID_SPACING = 0.006  # m between grid points (triage only)
GRID_TRUST = 0.004  # m: the grid decides only farther than this from the tolerance (the exact distance nearer)
PAD_ALIGN = 0.9  # cos: pad surface normals point at the other finger
PAD_SLAB = 0.002  # m: pad points lie within this of the innermost finger surface
PAD_DEPTH_SPAN = (0.1, 0.6)  # fraction of the pad's extent along the approach, from its base


@dataclass(frozen=True)
class GripperGeometry:
    """What the sampler needs to know about a parallel gripper, measured from its collision geometry."""

    finger_axis: np.ndarray  # (3,) unit, wrist frame, from the right finger to the left one
    approach: np.ndarray  # (3,) unit, wrist frame
    depth: tuple[float, float]  # m along the approach from the wrist origin to the pads' centre
    opening: tuple[float, float]  # m between the pads at the joint's lower / upper limit
    limits: tuple[float, float]  # the joint's limits

    @property
    def max_opening(self) -> float:
        return max(self.opening)

    def joint_for(self, opening: float) -> float:
        """Joint value that opens the pads `opening` m apart (linear between the limits)."""
        (o0, o1), (q0, q1) = self.opening, self.limits
        return float(np.clip(q0 + (opening - o0) * (q1 - q0) / (o1 - o0), min(q0, q1), max(q0, q1)))


@lru_cache(maxsize=None)
def gripper_geometry(spec: HandSpec) -> GripperGeometry:
    if spec.n_joints != 1 or len(spec.fingers) != 2:
        raise ValueError(f"hand {spec.name!r}: the antipodal sampler needs one joint and two fingers, "
                         f"got {spec.n_joints} joints and fingers {sorted(spec.fingers)}")
    hp = hand_points(spec)
    approach = np.asarray(spec.approach, dtype=np.float64)
    lim = tuple(float(v) for v in spec.joint_limits[0])
    (fa, links_a), (fb, links_b) = spec.fingers.items()

    def finger_pts(q, links):
        P = spec.link_poses(np.eye(4), [q])
        sel = np.isin(np.asarray(hp.link_names)[hp.link_index], links)
        R = np.stack([P[hp.link_names[k]] for k in hp.link_index[sel]])
        x = np.einsum("nij,nj->ni", R[:, :3, :3], hp.points[sel]) + R[:, :3, 3]
        n = np.einsum("nij,nj->ni", R[:, :3, :3], hp.normals[sel])
        return x, n

    # finger axis: the way finger a's link moves when the gripper opens
    move = spec.link_poses(np.eye(4), [lim[1]])[links_a[0]][:3, 3] - spec.link_poses(np.eye(4), [lim[0]])[links_a[0]][:3, 3]
    axis = move - (move @ approach) * approach
    axis /= np.linalg.norm(axis)

    def pads(q):
        (xa, na), (xb, nb) = finger_pts(q, links_a), finger_pts(q, links_b)
        ia = na @ -axis > PAD_ALIGN  # finger a's inner face looks towards b
        ib = nb @ axis > PAD_ALIGN
        sa, sb = xa[ia] @ axis, xb[ib] @ axis
        pa, pb = xa[ia][sa < sa.min() + PAD_SLAB], xb[ib][sb > sb.max() - PAD_SLAB]
        return sa.min() - sb.max(), np.concatenate([pa, pb]) @ approach

    gap0, _ = pads(lim[0])
    gap1, along = pads(lim[1])
    lo, hi = along.min(), along.max()
    depth = (lo + PAD_DEPTH_SPAN[0] * (hi - lo), lo + PAD_DEPTH_SPAN[1] * (hi - lo))
    return GripperGeometry(axis, approach, (float(depth[0]), float(depth[1])), (float(gap0), float(gap1)), lim)


def antipodal_rays(asset, p1: np.ndarray, n1: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 2 of the module doc on the asset's mesh, for surface points p1 (m, 3) with outward normals n1: closing
    directions d (m, 3) within CONE of -n1, the distance t (m,) to where the ray meets the surface
    again (inf: nowhere), and whether the exit normal is within CONE of d (an antipodal pair)."""
    import open3d as o3d

    m = len(p1)
    v = rng.normal(size=(m, 3))
    v -= np.sum(v * n1, 1, keepdims=True) * n1
    v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
    ang = rng.uniform(0, CONE, size=(m, 1))
    d = -n1 * np.cos(ang) + v * np.sin(ang)
    rays = np.concatenate([p1 + d * 1e-4, d], 1).astype(np.float32)
    hit = object_query(asset).scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64)
    prim = hit["primitive_ids"].numpy()
    fin = np.isfinite(t)
    n2 = np.zeros((m, 3))
    n2[fin] = np.asarray(asset.mesh.face_normals)[prim[fin]]
    return d, t, fin & (np.einsum("ij,ij->i", n2, d) >= np.cos(CONE))


def no_candidate_reason(stats: dict, opening: float) -> str:
    """Why the sampler kept no grasp, measured from its per-part `stats` (summed over calls): how
    many rays met the far side within the opening, how many only wider, and that the pairs it found
    had no collision-free approach (a bowl's thin wall gives pairs; its gripper then meets the rim)."""
    rays, pairs, wide = (sum(s[k] for s in stats.values()) for k in ("rays", "pairs", "too_wide"))
    if pairs == 0:
        return (f"of {rays} rays into the object none met its far side within the {100 * opening:.1f} cm opening "
                f"({wide} met it wider)")
    return (f"{pairs} of {rays} rays gave a pair within the {100 * opening:.1f} cm opening, none with a "
            f"collision-free approach of the open gripper")


class AntipodalSampler:
    """`surface`: what the collision check tests against, "hulls" (what physics simulates, see
    `optimizer.CollisionShape`) or "mesh" (v0); `by_part`: first contacts drawn round robin over
    parts (else uniformly over the surface, v0)."""

    def __init__(self, physics: PhysicsConfig | None = None, hand: str | HandSpec = "panda",
                 surface: str = "hulls", by_part: bool = True):
        self.surface, self.by_part = surface, by_part
        self.spec = get_hand(hand)
        self.geo = gripper_geometry(self.spec)
        self.hp = hand_points(self.spec)
        self.pregrasp = (physics or PhysicsConfig()).pregrasp_distance
        self.max_width = self.geo.max_opening
        self.stats: dict = {}
        # wrist-frame hand points at the fully open pose and per opening (fingers move rigidly)
        self._open = self._points_local(self.geo.limits[1])
        # the approach sweep checks a fixed subset; the grasp pose itself all points
        self._sweep = self._open[np.random.default_rng(0).permutation(len(self._open))[:SWEEP_POINTS]]

    @property
    def max_pair_width(self) -> float:
        """m: the widest antipodal pair the gripper takes (its opening less WIDTH_MARGIN)."""
        return self.max_width - WIDTH_MARGIN

    def field(self, asset):
        """The object's signed-distance grid for triage (coarse: GRID_SPACING; exact checks decide near it)."""
        import torch

        from .optimizer import GRID_MARGIN, ObjectField

        ext = float(np.ptp(asset.mesh.bounds, axis=0).max()) + 2 * GRID_MARGIN
        res = int(np.clip(np.ceil(ext / GRID_SPACING) + 1, 16, 48))
        return ObjectField(asset, 256, "cpu", torch.float32, res=res, surface=self.surface)

    def _points_local(self, q: float) -> np.ndarray:
        return self.hp.posed(self.spec.link_poses(np.eye(4), [q]))

    def _frames(self, y: np.ndarray, z: np.ndarray, centre: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(N, 4, 4) wrist poses whose finger axis is y and approach z, pads' centre at `centre`."""
        ga, gz = self.geo.finger_axis, self.geo.approach
        gx = np.cross(ga, gz)
        W = np.stack([gx, ga, gz], 1)  # wrist-frame columns of the canonical (x, y=fingers, z=approach)
        x = np.cross(y, z)
        Rw = np.stack([x, y, z], 2) @ W.T  # world <- wrist
        T = np.tile(np.eye(4), (len(y), 1, 1))
        T[:, :3, :3] = Rw
        T[:, :3, 3] = centre - z * depth[:, None]
        return T

    def _grid_distance(self, field, pts: np.ndarray) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        sd = np.full(len(pts), np.inf)
        lo = np.array([a[0] for a in field.axes])
        hi = np.array([a[-1] for a in field.axes])
        inside = np.all((pts > lo) & (pts < hi), 1)  # outside the grid box: far from the object
        u = (pts[inside] - lo) / (hi - lo) * (len(field.axes[0]) - 1)
        sd[inside] = map_coordinates(field.sdf_grid, [u[:, 2], u[:, 1], u[:, 0]], order=1)
        return sd

    def _clear(self, shape, field, pts: np.ndarray, tol: float) -> np.ndarray:
        """(N,) bool: every point of each row of pts (N, P, 3) has signed distance >= -tol. The grid
        decides rows it puts clearly inside (< -tol - GRID_TRUST) or clearly clear; the exact
        distance decides the points of the other rows that the grid puts within GRID_TRUST."""
        N, P = pts.shape[:2]
        sd = self._grid_distance(field, pts.reshape(-1, 3)).reshape(N, P)
        ok = sd.min(1) >= -tol
        unsure = np.flatnonzero((sd.min(1) >= -tol - GRID_TRUST) & (sd.min(1) < -tol + GRID_TRUST))
        if len(unsure):  # one exact call for the near points of every unsure row
            near = sd[unsure] < -tol + GRID_TRUST
            exact = shape.signed_distance(pts[unsure][near])
            starts = np.r_[0, np.cumsum(near.sum(1))[:-1]]
            ok[unsure] = np.minimum.reduceat(exact, starts) >= -tol
        return ok

    def _collision_free(self, shape, field, T: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N,) bool for wrist poses T (N, 4, 4) with joint values q (N,)."""
        pts = []
        for s in np.linspace(1.0, 0.0, N_APPROACH):
            off = T[:, :3, 3] - T[:, :3, 2] * self.pregrasp * s
            local = self._open if s == 0 else self._sweep
            pts.append(np.matmul(local[None], T[:, :3, :3].transpose(0, 2, 1)) + off[:, None])
        ok = self._clear(shape, field, np.concatenate(pts, 1), COLLISION_TOL)
        idx = np.flatnonzero(ok)
        if len(idx):  # closed to the grasp opening: the pads may touch
            x = np.stack([self._points_local(q[i]) @ T[i, :3, :3].T + T[i, :3, 3] for i in idx])
            ok[idx] = self._clear(shape, field, x, PAD_TOL)
        return ok

    def sample(self, asset, n: int, rng: np.random.Generator, max_tries: int | None = None,
               field=None) -> list[Grasp]:
        """Up to n collision-free antipodal grasps; `self.stats` says per part how many rays were
        cast, how many gave a pair the gripper can span, and how many grasps were kept."""
        field = field or self.field(asset)
        shape = field.shape  # collision checks: the chosen surface
        pc = asset.point_cloud(2048, seed=0)
        parts = [k for k in range(len(asset.part_names)) if np.any(pc.parts == k)]
        pools = {k: np.flatnonzero(pc.parts == k) for k in parts}
        stats = {asset.part_names[k]: {"rays": 0, "pairs": 0, "too_wide": 0, "kept": 0} for k in parts}
        out: list[Grasp] = []
        out_parts: list[int] = []
        tries = 0
        max_tries = max_tries or 50 * n
        max_w = self.max_pair_width
        while len(out) < n and tries < max_tries:
            m = int(np.clip(RAYS_PER_GRASP * (n - len(out)), *RAYS_PER_ROUND))
            tries += m
            if self.by_part:
                part = np.array([parts[(tries + j) % len(parts)] for j in range(m)])
                i = np.array([rng.choice(pools[k]) for k in part])
            else:
                i = rng.integers(len(pc.points), size=m)
                part = pc.parts[i].astype(np.int64)
            p1, n1 = pc.points[i].astype(np.float64), pc.normals[i].astype(np.float64)
            d, t, cone_ok = antipodal_rays(asset, p1, n1, rng)
            width_ok = cone_ok & (t >= MIN_WIDTH) & (t <= max_w)
            for k in parts:
                s = stats[asset.part_names[k]]
                s["rays"] += int(np.sum(part == k))
                s["pairs"] += int(np.sum(width_ok & (part == k)))
                s["too_wide"] += int(np.sum(cone_ok & (t > max_w) & (part == k)))
            idx = np.flatnonzero(width_ok)
            if not len(idx):
                continue
            # APPROACHES_PER_PAIR approach directions per pair, all checked in one go
            rep = np.repeat(idx, APPROACHES_PER_PAIR)
            y = d[rep]
            a = rng.normal(size=(len(rep), 3))
            a -= np.sum(a * y, 1, keepdims=True) * y
            z = a / (np.linalg.norm(a, axis=1, keepdims=True) + 1e-12)
            centre = p1[rep] + y * t[rep, None] / 2
            T = self._frames(y, z, centre, rng.uniform(*self.geo.depth, size=len(rep)))
            q = np.array([self.geo.joint_for(min(self.max_width, w + WIDTH_MARGIN)) for w in t[rep]])
            ok = self._collision_free(shape, field, T, q).reshape(len(idx), APPROACHES_PER_PAIR)
            for r, j in enumerate(idx):
                if len(out) >= n or not ok[r].any():
                    continue
                c = r * APPROACHES_PER_PAIR + int(np.argmax(ok[r]))
                out.append(Grasp(self.spec.name, T[c, :3, 3], Rotation.from_matrix(T[c, :3, :3]).as_rotvec(), [q[c]]))
                out_parts.append(int(part[j]))
                stats[asset.part_names[part[j]]]["kept"] += 1
        self.stats = stats
        self.last_parts = np.asarray(out_parts, dtype=np.int64)
        return out
