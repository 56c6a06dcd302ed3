"""DexGraspNet-style grasp optimisation for dexterous hands, batched torch (any `HandSpec`).

Energy (per hand of the batch), with DexGraspNet's weights (Wang et al., ICRA 2023, arXiv:2210.02697;
github.com/PKU-EPIC/DexGraspNet):

    E = E_fc + W_DIS * E_dis + W_PEN * E_pen + W_SPEN * E_spen + W_JOINTS * E_joints

- E_fc: ||G c||^2 over the N_CONTACTS chosen contact points x_i with object normals c_i
  (G c = [sum c_i ; sum x_i x c_i]): force closure with frictionless normal forces.
- E_dis: sum_i |SDF_obj(x_i)| of the chosen contact points.
- E_pen: sum over object surface points of their depth inside the hand's collision geoms (the
  metrics' geoms, `mg_env.metrics.geometry.hand_geoms`, exact inside for every geom type: box,
  sphere, capsule, cylinder, convex mesh by its hull planes), plus sum over hand surface points of
  their depth inside the object. Only (point, geom) pairs within the geom's bounding sphere are
  evaluated (found without gradient): the same value as the dense sum at a fraction of the cost.
- E_spen: sum over keypoint pairs on links of different fingers of max(0, margin - dist), margin =
  SPEN_MARGIN or 0.9 x the pair's distance in the open pose when that is smaller.
- E_joints: hinge on the joint limits.

SDF_obj: the metrics' signed distance (`mg_env.metrics.object_query`: open3d's exact distance,
sign by a 3-ray vote) sampled once per object on a 64^3 grid around the object (bounding box +
4 cm), trilinear interpolation with torch grid_sample (differentiable; no CUDA-only SDF library);
contact normals are the normalised SDF gradient.

Optimiser: RMSProp-like steps (per-dimension scale / sqrt(EMA of squared gradient)); each contact
index resampled with p = switch_p per step; Metropolis accept / reject. DexGraspNet runs 6000
steps, decaying the step x0.95 every 50 steps and the temperature (T0 = 18) x0.95 every 30 steps;
in a few hundred steps that schedule never cools (T stays above 10), so with schedule="relative"
(the default) step and temperature decay geometrically over the run to step_end / temp_end.
Hands that pass the gates (E_fc, E_dis, penetration depth, E_spen) are frozen and leave the batch
(early stopping): the remaining steps cost only what is still moving.

Initialisation (init="parts", the default): each hand of the batch is given an object part (round
robin over the parts a hand can hold), a surface point of that part and its outward normal, a
jittered approach along the normal, random roll, the grasp centre a few mm outside; init_oversample
poses are drawn per hand and the one with the least initial penetration is kept, so hands start on
the side that has room (not inside a mug's body when aiming at its handle). init="hull" is the
older start on the object's convex hull (kept to measure "before").
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from scipy.spatial.transform import Rotation as Rot

from mg_env.hands import HandSpec, get_hand
from mg_env.hands.fk import TorchHand, axis_angle_to_matrix
from mg_env.hands.surface import hand_points
from mg_env.metrics import object_query
from mg_env.metrics.geometry import hand_geoms

from .contacts import load_candidates

W_DIS, W_PEN, W_SPEN, W_JOINTS = 100.0, 100.0, 10.0, 1.0
W_ANCHOR = 100.0  # init="parts": keeps a hand's grasp centre near the part it was started on ...
ANCHOR_RADIUS = 0.03  # m ... beyond this distance from its start point (a hinge, squared)
SPEN_MARGIN = 0.018  # m between keypoints of different fingers (DexGraspNet: 0.02)
GRID_RES = 64  # object SDF grid points per axis, at most ...
GRID_SPACING = 0.003  # m ... and no finer than this (small objects get smaller, cheaper grids)
GRID_MIN_RES = 32
GRID_MARGIN = 0.04  # m around the object bounding box
CLOSE_STEP = 0.05  # rad per closing step (a 5 cm finger link's tip moves 2.5 mm)
CLOSE_CLEARANCE = 0.001  # m: a finger stops this short of the surface (the judge's squeeze presses it in)
APPROACH_SPAN = (-0.04, 0.06)  # m along the approach axis from the start pose, scanned ...
APPROACH_SCAN = 51  # ... 2 mm apart
APPROACH_CLEARANCE = 0.004  # m: the open hand stops this short of the object
TOUCH_DISTANCE = 0.002  # m: a hand point this close to the object counts as touching it (contact_balance)
MIN_PART_EXTENT = 0.015  # m: a part smaller than this (a can's tab, a switch) is not a grasp target


@dataclass
class OptimConfig:
    batch: int = 64
    steps: int = 200
    n_contacts: int = 4
    step_pos: float = 0.004  # m per step (RMS-normalised)
    step_rot: float = 0.02  # rad per step
    step_joint: float = 0.03  # rad per step
    schedule: str = "relative"  # "relative": decay over the run to *_end; "absolute": DexGraspNet's per-step decay
    step_end: float = 0.1  # relative: final step size / initial
    temp_end: float = 0.01  # relative: final temperature
    step_decay: float = 0.95  # absolute: x0.95 every `step_decay_every` steps
    step_decay_every: int = 50
    ema: float = 0.98  # EMA of squared gradients
    temp0: float = 18.0
    temp_decay: float = 0.95  # absolute: x0.95 every `temp_decay_every` steps
    temp_decay_every: int = 30
    switch_p: float = 0.5  # per contact, per step (relative schedule: decays to switch_p_end)
    switch_p_end: float = 0.05  # late steps mostly refine the chosen contacts onto the surface
    init: str = "parts"  # "parts" (part- and room-aware) or "hull" (convex hull of the whole object)
    init_oversample: int = 4  # parts: poses drawn per hand, the least penetrating kept
    init_dist: tuple[float, float] = (0.005, 0.03)  # m, grasp centre outside the surface
    init_tilt: float = 0.3  # rad, jitter of the approach direction
    init_joint_jitter: float = 0.1  # rad (Gaussian)
    n_object_points: int = 2048  # object surface points for E_pen (cheap with the sparse pair search)
    surface: str = "hulls"  # object geometry: "hulls" (what physics simulates) or "mesh" (v0)
    n_hand_points: int = 1024  # hand surface points checked against the object (512 missed 7 mm fingertip penetrations)
    weights: dict = field(default_factory=lambda: {"dis": W_DIS, "pen": W_PEN, "spen": W_SPEN, "joints": W_JOINTS})
    # Gates after optimisation (DexGraspNet: E_fc < 0.3, E_dis < 0.005 m, E_pen < 0.001). Here the
    # penetration gate is the deepest point (max_pen_depth, m), the quantity the physics judge limits;
    # None disables a gate. The physics filter has the final word; gates only order / drop candidates.
    max_fc: float | None = 0.3
    max_dis: float | None = 0.005  # m, sum over contacts
    max_pen_depth: float = 0.003  # m
    max_pen: float = 0.02  # sum of depths (m): candidates above it are never tested
    max_spen: float = 0.05
    early_stop: bool = True  # freeze hands that pass every gate

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def legacy(cls, **kw) -> "OptimConfig":
        """The settings of the first dataset build (v0): 64 x 300 steps, DexGraspNet's absolute
        decay, convex-hull start, the mesh as object surface, 1024 object points, no gates but
        penetration, no early stop."""
        base = cls(batch=64, steps=300, schedule="absolute", init="hull", n_object_points=1024, n_hand_points=512, surface="mesh",
                   max_fc=None, max_dis=None, max_pen_depth=np.inf, early_stop=False)
        return replace(base, **kw)


_TYPES = ("box", "sphere", "capsule", "cylinder", "mesh")


class HandGeometry:
    """The hand's collision geoms (from `mg_env.metrics.geometry.hand_geoms`, the metrics' own
    extraction) as torch tensors: signed distance of points in geom frames, penetration depth of
    object points, and keypoints for self-penetration."""

    def __init__(self, spec: HandSpec, th: TorchHand):
        idx = {n: i for i, n in enumerate(th.link_names)}
        geoms = hand_geoms(spec)
        kw = dict(device=th.device, dtype=th.dtype)
        self.device, self.dtype = th.device, th.dtype
        self.link = torch.tensor([idx[g.link] for g in geoms], dtype=torch.long, device=th.device)
        self.pose = torch.tensor(np.stack([g.pose for g in geoms]), **kw)  # (G, 4, 4) in the link frame
        self.type = torch.tensor([_TYPES.index(g.type) for g in geoms], dtype=torch.long, device=th.device)
        size = np.zeros((len(geoms), 3))
        for i, g in enumerate(geoms):
            size[i, :len(g.size)] = g.size[:3]
        self.size = torch.tensor(size, **kw)
        self.radius = torch.tensor([g.radius for g in geoms], **kw)
        self.mesh_planes = {i: torch.tensor(g.planes, **kw) for i, g in enumerate(geoms) if g.type == "mesh"}
        # self-penetration keypoints: along each geom's main axis, pairs on links of different fingers
        kps, kps_link = [], []
        for g in geoms:
            if g.type == "box":
                ax = int(np.argmax(g.size))
                loc = [np.eye(3)[ax] * s * g.size[ax] for s in (-0.6, 0.0, 0.6)]
            elif g.type in ("capsule", "cylinder"):
                loc = [np.array([0, 0, s * g.size[1]]) for s in (-1.0, 0.0, 1.0)]
            elif g.type == "sphere":
                loc = [np.zeros(3)]
            else:  # convex mesh: along the longest axis of its bounds
                c, half = g.box.mean(0), (g.box[1] - g.box[0]) / 2
                ax = int(np.argmax(half))
                loc = [c + np.eye(3)[ax] * s * half[ax] for s in (-0.6, 0.0, 0.6)]
            for p in loc:
                kps.append((g.pose @ np.r_[p, 1])[:3])
                kps_link.append(g.link)
        f = np.array([spec.finger_of_link(l) for l in kps_link])
        real = np.isin(f, list(spec.fingers))
        pair = (f[:, None] != f[None, :]) & real[:, None] & real[None, :]
        self.kp_link = torch.tensor([idx[l] for l in kps_link], dtype=torch.long, device=th.device)
        self.kp = torch.tensor(np.stack(kps), **kw)
        self.kp_pair = torch.tensor(np.triu(pair, 1), device=th.device)

    def local_sd(self, gi: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(N,) signed distance of points x (N, 3), each in the frame of its geom gi (N,): exact
        inside every type; outside exact for box/sphere/capsule/cylinder, a positive lower bound
        for meshes (max over hull planes), as `mg_env.metrics.geometry.geom_signed_distance`."""
        out = x.new_zeros(len(x))
        t = self.type[gi]
        s = self.size[gi]
        m = t == 0
        if m.any():
            q = x[m].abs() - s[m]
            out[m] = q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)
        m = t == 1
        if m.any():
            out[m] = x[m].norm(dim=-1) - s[m, 0]
        m = t == 2
        if m.any():
            xm, sm = x[m], s[m]
            z = torch.maximum(torch.minimum(xm[:, 2], sm[:, 1]), -sm[:, 1])
            out[m] = torch.cat([xm[:, :2], (xm[:, 2] - z)[:, None]], -1).norm(dim=-1) - sm[:, 0]
        m = t == 3
        if m.any():
            xm, sm = x[m], s[m]
            d = torch.stack([xm[:, :2].norm(dim=-1) - sm[:, 0], xm[:, 2].abs() - sm[:, 1]], -1)
            out[m] = d.max(-1).values.clamp(max=0) + d.clamp(min=0).norm(dim=-1)
        for j, pl in self.mesh_planes.items():
            m = gi == j
            if m.any():
                out[m] = (x[m] @ pl[:, :3].T - pl[:, 3]).max(-1).values
        return out

    def penetration(self, poses: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Object points x (P, 3) against the hand posed by link poses (B, L, 4, 4): (sum of depths
        over (point, geom) pairs, deepest point) per hand, both (B,) and >= 0."""
        B, G = poses.shape[0], len(self.link)
        T = poses[:, self.link] @ self.pose  # (B, G, 4, 4) geoms in the object frame
        R, t = T[..., :3, :3].reshape(-1, 3, 3), T[..., :3, 3].reshape(-1, 3)
        with torch.no_grad():  # candidate pairs: points inside the geom's bounding sphere
            near = torch.cdist(t, x) < self.radius.repeat(B)[:, None]
            bg, p = near.nonzero(as_tuple=True)
        total = poses.new_zeros(B)
        if len(bg) == 0:
            return total + 0.0 * poses.sum((1, 2, 3)), total.detach()
        local = ((x[p] - t[bg])[:, None, :] @ R[bg])[:, 0]  # R^T (x - t)
        depth = (-self.local_sd(bg % G, local)).clamp(min=0)
        b = bg // G
        deepest = poses.new_zeros(B).scatter_reduce(0, b, depth.detach(), "amax")
        return total.index_add(0, b, depth), deepest

    def keypoints(self, poses: torch.Tensor) -> torch.Tensor:
        T = poses[:, self.kp_link]
        return torch.einsum("bkij,kj->bki", T[..., :3, :3], self.kp) + T[..., :3, 3]


class CollisionShape:
    """The object as the physics judge sees it: the union of its convex collision hulls
    (`Asset.collision_hulls`, CoACD pieces for library objects). They differ from the mesh where
    it is concave: measured, the hulls of frying_pan_000 hold 9.6x the mesh volume and those of
    bowl_000 2x, and 17-38 % of the surface of mug_000 / kettle_000 / bowl_000 lies more than 3 mm
    inside a hull. A grasp shaped on the mesh there starts inside the hulls and the judge's
    initial-penetration check rejects it, so synthesis shapes grasps on this surface.

    signed_distance: open3d's exact distance to the hull triangles, negative inside any hull.
    """

    def __init__(self, asset):
        import open3d as o3d
        import trimesh

        self._o3c = o3d.core
        hulls = [trimesh.Trimesh(np.asarray(h, dtype=np.float64)).convex_hull for h in asset.collision_hulls]
        self.hulls = hulls
        self.hull_scenes = []
        for h in hulls:
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(h.vertices.astype(np.float32)), o3d.core.Tensor(h.faces.astype(np.uint32)))
            self.hull_scenes.append(sc)
        v = np.concatenate([h.vertices for h in hulls]).astype(np.float32)
        f = np.concatenate([h.faces + o for h, o in zip(hulls, np.cumsum([0] + [len(h.vertices) for h in hulls])[:-1])])
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))

    def inside(self, pts: np.ndarray) -> np.ndarray:
        """(N,) bool: inside some hull (open3d occupancy per hull, a 3-ray vote; each hull is closed
        and convex, so the vote is exact away from its surface: 100x faster than the hull planes)."""
        p = self._o3c.Tensor(np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 3))
        out = np.zeros(len(pts), dtype=bool)
        for sc in self.hull_scenes:
            out |= sc.compute_occupancy(p, nsamples=3).numpy() > 0.5
        return out

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        if len(pts) == 0:
            return np.zeros(0)
        p = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 3)
        dist = self.scene.compute_distance(self._o3c.Tensor(p)).numpy().astype(np.float64)
        return np.where(self.inside(p.astype(np.float64)), -dist, dist)

    def surface_points(self, n: int, seed: int = 0) -> np.ndarray:
        """About n points on the boundary of the union (hull surface not inside another hull)."""
        import trimesh

        rng = np.random.default_rng(seed)
        area = np.array([h.area for h in self.hulls])
        pts = []
        for h, a in zip(self.hulls, area):
            m = max(8, int(round(2 * n * a / area.sum())))
            pts.append(trimesh.sample.sample_surface(h, m, seed=int(rng.integers(2**31)))[0])
        pts = np.concatenate(pts)
        pts = pts[self.signed_distance(pts) > -1e-4]
        return pts[rng.permutation(len(pts))[:n]]


def collision_shape(asset) -> CollisionShape:
    """The cached `CollisionShape` of `asset` (stored on the asset object itself)."""
    c = asset.__dict__.get("_mg_collision_shape")
    if c is None:
        c = asset.__dict__["_mg_collision_shape"] = CollisionShape(asset)
    return c


class ObjectField:
    """Object SDF (outside > 0) and outward normals on a regular grid, trilinearly interpolated.

    The grid (res^3 over the bounding box + GRID_MARGIN, res: GRID_SPACING apart, GRID_MIN_RES to
    GRID_RES points per axis) is filled once per object with the
    exact signed distance of the surface the physics judge uses (surface="hulls": `CollisionShape`)
    or of the mesh (surface="mesh": the metrics' signed distance, open3d's exact distance, sign by
    a 3-ray vote); normals are the normalised grid gradient. Outside the grid the distance to the
    grid box is added. Differentiable in x. `pen_points` lie on the same surface.
    """

    def __init__(self, asset, n_pen: int, device, dtype, seed: int = 0, res: int = 0, surface: str = "hulls"):
        if surface not in ("hulls", "mesh"):
            raise ValueError(f"ObjectField surface must be 'hulls' or 'mesh', got {surface!r}")
        shape = collision_shape(asset) if surface == "hulls" else object_query(asset)
        self.shape = shape
        bounds = (np.concatenate([h.vertices for h in shape.hulls]) if surface == "hulls" else asset.mesh.vertices)
        lo = bounds.min(0) - GRID_MARGIN
        hi = bounds.max(0) + GRID_MARGIN
        res = res or int(np.clip(np.ceil((hi - lo).max() / GRID_SPACING) + 1, GRID_MIN_RES, GRID_RES))
        axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
        Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        q = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
        sdf = shape.signed_distance(q).reshape(res, res, res)
        self.sdf_grid = sdf  # numpy (z, y, x), for numpy users (the gripper sampler)
        self.axes = axes
        gz, gy, gx = np.gradient(sdf, axes[2], axes[1], axes[0])
        nrm = np.stack([gx, gy, gz], 0)
        nrm /= np.linalg.norm(nrm, axis=0, keepdims=True) + 1e-9
        vol = np.concatenate([sdf[None], nrm], 0)[None]  # (1, 4, D=z, H=y, W=x)
        self.vol = torch.tensor(vol, device=device, dtype=dtype)
        self.vol_sdf = self.vol[:, :1].contiguous()  # distance only: 4x cheaper where normals are not needed
        self.lo = torch.tensor(lo, device=device, dtype=dtype)
        self.hi = torch.tensor(hi, device=device, dtype=dtype)
        if surface == "hulls":  # hull corners poke deepest into a hand: every vertex, then samples
            verts = np.unique(np.concatenate([h.vertices for h in shape.hulls]), axis=0)
            verts = verts[shape.signed_distance(verts) > -1e-4]  # on the union's boundary
            pen = np.concatenate([verts, shape.surface_points(max(0, n_pen - len(verts)), seed=seed)])
        else:
            pen = asset.point_cloud(max(n_pen, 256), seed=seed).points[:n_pen]
        self.pen_points = torch.tensor(np.asarray(pen), device=device, dtype=dtype)

    def _sample(self, vol: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        xc = torch.minimum(torch.maximum(x, self.lo), self.hi)
        outside = (x - xc).norm(dim=-1)
        u = 2 * (xc - self.lo) / (self.hi - self.lo) - 1
        B, K = x.shape[:2]
        out = torch.nn.functional.grid_sample(vol.expand(B, -1, -1, -1, -1), u.reshape(B, K, 1, 1, 3),
                                              mode="bilinear", align_corners=True)[..., 0, 0]  # (B, C, K)
        return torch.cat([out[:, :1] + outside[:, None], out[:, 1:]], 1)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, K, 3) -> signed distance (B, K)."""
        return self._sample(self.vol_sdf, x)[:, 0]

    def sdf(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, K, 3) -> (signed distance (B, K), outward unit normal (B, K, 3))."""
        out = self._sample(self.vol, x)
        n = out[:, 1:].transpose(1, 2)
        n = n / (n.norm(dim=-1, keepdim=True) + 1e-9)
        return out[:, 0], n


def contact_balance(d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """(B,) length of the mean outward normal over the hand points touching the object (within
    TOUCH_DISTANCE; 1 where none touches): 0 when the contact normals cancel (the frictionless
    force-closure condition of E_fc, over every touching point instead of 4 chosen ones). Measured on
    closed Shadow candidates: 58 % of the lowest quarter held, 10 % of the upper half."""
    touch = (d < TOUCH_DISTANCE).to(n.dtype)
    mean = (n * touch[..., None]).sum(1) / touch.sum(1).clamp(min=1)[:, None]
    return torch.where(touch.sum(1) > 0, mean.norm(dim=-1), torch.ones_like(mean[:, 0]))


def graspable_parts(asset, min_extent: float = MIN_PART_EXTENT) -> list[int]:
    """Parts whose surface spans at least `min_extent` (every part when none does)."""
    mesh = asset.mesh
    out = []
    for k in range(len(asset.part_names)):
        f = np.flatnonzero(asset.face_parts == k)
        if len(f) and np.ptp(mesh.vertices[mesh.faces[f].ravel()], axis=0).max() >= min_extent:
            out.append(k)
    return out or list(range(len(asset.part_names)))


class DexOptimizer:
    def __init__(self, hand: str | HandSpec, config: OptimConfig | None = None, device=None):
        self.spec = get_hand(hand)
        self.cfg = config or OptimConfig()
        self.th = TorchHand(self.spec, device=device)
        self.device, self.dtype = self.th.device, self.th.dtype
        self.geom = HandGeometry(self.spec, self.th)
        cand = load_candidates(self.spec)
        idx = {n: i for i, n in enumerate(self.th.link_names)}
        kw = dict(device=self.device, dtype=self.dtype)
        self.cand_link = torch.tensor([idx[l] for l in cand.link_names], dtype=torch.long, device=self.device)
        self.cand_p = torch.tensor(cand.points, **kw)
        self.cand_names = cand.link_names
        lim = self.spec.joint_limits
        self.lo = torch.tensor(lim[:, 0], **kw)
        self.hi = torch.tensor(lim[:, 1], **kw)
        n_hp = self.th.n_points
        sel = np.random.default_rng(0).choice(n_hp, min(self.cfg.n_hand_points, n_hp), replace=False)
        hp = hand_points(self.spec)
        self.hp_link = torch.tensor([idx[hp.link_names[k]] for k in hp.link_index[sel]], dtype=torch.long, device=self.device)
        self.hp_local = torch.tensor(hp.points[sel], **kw)
        # grasp centre in the wrist frame: centroid of the finger candidates at a half-closed pose
        q = torch.tensor(self.spec.closed_pose(np.asarray(self.spec.open_pose), 0.4), **kw)
        g0 = torch.cat([torch.zeros(6, **kw), q])[None]
        P = self.th.link_poses(g0)
        pts = self._contact_points(P, torch.arange(len(self.cand_link), device=self.device)[None])
        self.centre = pts[0].mean(0).detach().cpu().numpy()
        self.centre_t = torch.tensor(self.centre, **kw)
        # self-penetration margin per keypoint pair: SPEN_MARGIN, or less for pairs that are closer
        # already in the open pose (neighbouring knuckles of a compact hand such as the Ability)
        with torch.no_grad():
            g_open = torch.cat([torch.zeros(6, **kw), torch.tensor(self.spec.open_pose, **kw)])[None]
            kp = self.geom.keypoints(self.th.link_poses(g_open))[0]
            self.spen_margin = torch.clamp(0.9 * torch.cdist(kp, kp), max=SPEN_MARGIN) * self.geom.kp_pair

    def object_field(self, asset) -> ObjectField:
        key = asset.object_id
        cache = self.__dict__.setdefault("_fields", {})
        if key not in cache:
            cache[key] = ObjectField(asset, self.cfg.n_object_points, self.device, self.dtype, surface=self.cfg.surface)
        return cache[key]

    # --- geometry ------------------------------------------------------------------------------
    def _contact_points(self, poses: torch.Tensor, cidx: torch.Tensor) -> torch.Tensor:
        T = poses[:, self.cand_link][torch.arange(poses.shape[0], device=self.device)[:, None], cidx]  # (B, K, 4, 4)
        return (T[..., :3, :3] @ self.cand_p[cidx][..., None])[..., 0] + T[..., :3, 3]

    def _hand_points(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, n_hand_points, 3) the selected hand surface points (only those are posed)."""
        T = poses[:, self.hp_link]
        return (T[..., :3, :3] @ self.hp_local[None, :, :, None])[..., 0] + T[..., :3, 3]

    def energy(self, g: torch.Tensor, cidx: torch.Tensor, obj: ObjectField,
               anchor: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Energy terms per hand (B,); "pen_depth" (deepest penetration, m) is for gating only.
        `anchor` (B, 3): start points on the target parts (the anchor term, init="parts")."""
        w = self.cfg.weights
        P = self.th.link_poses(g)
        x = self._contact_points(P, cidx)
        d, n = obj.sdf(x)
        e_dis = d.abs().sum(-1)
        c = -n  # inward normals (the force direction on the object)
        force = c.sum(1)
        torque = torch.cross(x, c, dim=-1).sum(1)
        e_fc = (force ** 2).sum(-1) + (torque ** 2).sum(-1)
        e_pen, deepest = self.geom.penetration(P, obj.pen_points)
        hd = obj.distance(self._hand_points(P))
        inside = (-hd).clamp(min=0)
        e_pen = e_pen + inside.sum(-1)
        kp = self.geom.keypoints(P)
        dd = torch.cdist(kp, kp)
        e_spen = ((self.spen_margin - dd).clamp(min=0) * self.geom.kp_pair).sum((-1, -2))
        q = g[:, 6:]
        e_j = ((q - self.hi).clamp(min=0) + (self.lo - q).clamp(min=0)).sum(-1)
        total = e_fc + w["dis"] * e_dis + w["pen"] * e_pen + w["spen"] * e_spen + w["joints"] * e_j
        e_anchor = torch.zeros_like(total)
        if anchor is not None:
            centre = (P[:, self.th._root, :3, :3] @ self.centre_t) + P[:, self.th._root, :3, 3]
            e_anchor = ((centre - anchor).norm(dim=-1) - ANCHOR_RADIUS).clamp(min=0) ** 2
            total = total + W_ANCHOR * e_anchor
        return {"total": total, "fc": e_fc, "anchor": e_anchor, "dis": e_dis, "pen": e_pen, "spen": e_spen, "joints": e_j,
                "pen_depth": torch.maximum(deepest, inside.detach().max(-1).values)}

    def passes(self, E: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B,) bool: the gates of the config (see OptimConfig)."""
        cfg = self.cfg
        ok = (E["pen"] < cfg.max_pen) & (E["spen"] < cfg.max_spen) & (E["pen_depth"] < cfg.max_pen_depth)
        if cfg.max_fc is not None:
            ok &= E["fc"] < cfg.max_fc
        if cfg.max_dis is not None:
            ok &= E["dis"] < cfg.max_dis
        return ok

    # --- closing to contact -----------------------------------------------------------------------
    def _moved_points(self) -> torch.Tensor:
        """(n_joints, n_hand_points) bool: the hand points that move when a grasp joint moves (the links
        distal of it), for the closing joints (`spec.squeeze` != 0) only."""
        out = self.__dict__.get("_moved")
        if out is None:
            spec, kw = self.spec, dict(device=self.device, dtype=self.dtype)
            q0 = torch.tensor(spec.closed_pose(np.asarray(spec.open_pose), 0.4), **kw)
            with torch.no_grad():
                g = torch.cat([torch.zeros(6, **kw), q0])[None].repeat(spec.n_joints + 1, 1)
                g[1:, 6:] += 0.1 * torch.eye(spec.n_joints, **kw)
                P = self.th.link_poses(g)
                moved = (P[1:] - P[:1]).abs().amax((-1, -2)) > 1e-6  # (n_joints, L)
            sq = torch.tensor(np.asarray(spec.squeeze) != 0, device=self.device)
            out = self._moved = moved[:, self.hp_link] & sq[:, None]
        return out

    def close_fingers(self, g: torch.Tensor, obj: ObjectField) -> torch.Tensor:
        """The fingers closed from `g`'s joints along the closing direction (`spec.squeeze`) until they
        touch, link by link as GraspIt's auto-grasp does: every closing joint advances CLOSE_STEP rad at
        a time and stops once a link it moves would come within CLOSE_CLEARANCE of the object (the
        joints distal of a touching link go on, so a finger wraps). The judge closes from the open
        pose to the grasp joints and then squeezes past them: a finger that stops short of the
        surface never presses, one that starts inside it fails the initial-penetration rule."""
        sq = torch.tensor(np.asarray(self.spec.squeeze, dtype=np.float64), device=self.device, dtype=self.dtype)
        moved = self._moved_points().to(self.dtype)  # (J, P)
        q = g[:, 6:].clone()
        active = (sq != 0).expand_as(q).clone()
        with torch.no_grad():
            for _ in range(int(np.ceil(float((self.hi - self.lo).max()) / CLOSE_STEP))):
                q_try = torch.minimum(torch.maximum(q + CLOSE_STEP * sq * active, self.lo), self.hi)
                d = obj.distance(self._hand_points(self.th.link_poses(torch.cat([g[:, :6], q_try], 1))))
                hit = ((d < CLOSE_CLEARANCE).to(self.dtype) @ moved.T) > 0  # (B, J): a moved point touches
                active &= ~hit & (q_try != q)
                q = torch.where(hit, q, q_try)
                if not bool(active.any()):
                    break
        return torch.cat([g[:, :6], q], 1)

    def approach_and_close(self, g: torch.Tensor, obj: ObjectField) -> torch.Tensor:
        """The judge's own motion, done geometrically: the hand with its fingers open (`opened_pose`)
        slid along its approach axis to APPROACH_CLEARANCE from the object (the farthest in of the
        leading clear run of APPROACH_SCAN offsets), then every finger closed from the open pose to
        its first contact (`close_fingers`). Palm-side grasps: the palm (or the open fingers) stop
        just short of the surface, and the fingers wrap what lies in front of the palm."""
        kw = dict(device=self.device, dtype=self.dtype)
        q_open = torch.tensor(np.stack([self.spec.opened_pose(q) for q in g[:, 6:].detach().cpu().double().numpy()]), **kw)
        with torch.no_grad():
            R = axis_angle_to_matrix(g[:, 3:6])
            a = R @ torch.tensor(self.spec.approach, **kw)  # (B, 3) approach in the object frame
            offsets = torch.linspace(*APPROACH_SPAN, APPROACH_SCAN, **kw)
            sd = []
            for s in offsets:
                gg = torch.cat([g[:, :3] + s * a, g[:, 3:6], q_open], 1)
                sd.append(obj.distance(self._hand_points(self.th.link_poses(gg))).min(1).values)
            n = torch.cumprod((torch.stack(sd, 0) >= APPROACH_CLEARANCE).to(self.dtype), 0).sum(0).long()
            s = torch.where(n > 0, offsets[(n - 1).clamp(min=0)], torch.zeros_like(n, dtype=self.dtype))
            out = torch.cat([g[:, :3] + s[:, None] * a, g[:, 3:6], q_open], 1)
        return self.close_fingers(out, obj)

    def sample_closed(self, asset, seed: int = 0, parts: list[int] | None = None) -> dict:
        """A batch of grasps without gradient steps: the part-aimed starts (`initial`), slid in and
        closed to contact (`approach_and_close`), ranked by `contact_balance` (lower first). Measured
        on hammer_000, bottle_000, cube_4cm and mug_000, 16 starts each: 14 of 64 Shadow grasps held
        (2 of 59 after 100 optimiser steps, at 3.5x the CPU time); on 8 bench objects Allegro 52 of
        128. Returns what `run` returns for the keys `generate` reads."""
        rng = np.random.default_rng(seed)
        obj = self.object_field(asset)
        t0 = time.perf_counter()
        g = self.approach_and_close(self.initial(asset, rng, obj, parts), obj)
        with torch.no_grad():
            P = self.th.link_poses(g)
            x = self._hand_points(P)
            d, n = obj.sdf(x)
            balance = contact_balance(d, n)
            # the hand points nearest the surface stand for the contacts (the part they touch)
            near = d.topk(self.cfg.n_contacts, dim=1, largest=False).indices
            xc = torch.gather(x, 1, near[..., None].expand(-1, -1, 3))
        g = _rotation_within_pi(g)
        ones = np.ones(len(g), dtype=bool)
        return {"grasps": g.cpu().numpy().astype(np.float64), "energy": {"total": balance.cpu().numpy().astype(np.float64)},
                "contact_points": xc.cpu().numpy().astype(np.float64), "selected": ones, "gates": ones,
                "parts": self.last_parts, "wall_time": time.perf_counter() - t0}

    # --- initialisation --------------------------------------------------------------------------
    def _pose(self, p: np.ndarray, nrm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A grasp vector: grasp centre outside p along the (jittered) normal, palm facing it."""
        cfg, spec = self.cfg, self.spec
        tilt = rng.normal(size=3)
        tilt -= tilt @ nrm * nrm
        tilt = tilt / (np.linalg.norm(tilt) + 1e-12) * rng.uniform(0, cfg.init_tilt)
        inward = Rot.from_rotvec(tilt).apply(-nrm)
        R_align = _align(np.asarray(spec.approach, dtype=np.float64), inward)
        R = Rot.from_rotvec(inward * rng.uniform(-np.pi, np.pi)).as_matrix() @ R_align
        t = p + nrm * rng.uniform(*cfg.init_dist) - R @ self.centre
        hints = spec.synthesis
        q = np.asarray(spec.open_pose) + rng.uniform(*hints.init_close) * np.asarray(spec.squeeze)
        q = q + rng.normal(0, cfg.init_joint_jitter, size=len(q))
        for jn, (a, b) in hints.init_joints.items():
            q[spec.joint_names.index(jn)] = rng.uniform(a, b)
        q = np.clip(q, spec.joint_limits[:, 0], spec.joint_limits[:, 1])
        return np.concatenate([t, Rot.from_matrix(R).as_rotvec(), q])

    def initial(self, asset, rng: np.random.Generator, obj: ObjectField | None = None,
                parts: list[int] | None = None) -> torch.Tensor:
        """(batch, grasp_dim) start poses (see the module docstring); `self.last_parts` holds the
        target part of each hand (-1 for init="hull"). `parts`: the parts to aim at (default: every
        part `graspable_parts` lists)."""
        cfg = self.cfg
        if cfg.init == "hull":
            import trimesh

            hull = asset.mesh.convex_hull
            pts, faces = trimesh.sample.sample_surface(hull, cfg.batch, seed=int(rng.integers(2**31)))
            out = [self._pose(p, n, rng) for p, n in zip(pts, hull.face_normals[faces])]
            self.last_parts = np.full(cfg.batch, -1)
            self.last_anchor = None
            return torch.tensor(np.stack(out), device=self.device, dtype=self.dtype)
        if cfg.init != "parts":
            raise ValueError(f"OptimConfig.init must be 'parts' or 'hull', got {cfg.init!r}")
        obj = obj or self.object_field(asset)
        pc = asset.point_cloud(4096, seed=1)
        parts = list(parts) if parts else graspable_parts(asset)
        target = np.array([parts[i % len(parts)] for i in range(cfg.batch)])
        k = max(1, cfg.init_oversample)
        cand, starts = [], []
        for part in np.repeat(target, k):
            pool = np.flatnonzero(pc.parts == part)
            i = rng.choice(pool)
            starts.append(pc.points[i])
            cand.append(self._pose(pc.points[i].astype(np.float64), pc.normals[i].astype(np.float64), rng))
        g = torch.tensor(np.stack(cand), device=self.device, dtype=self.dtype)
        with torch.no_grad():  # room: the least penetrating of the k draws per hand
            P = self.th.link_poses(g)
            pen, _ = self.geom.penetration(P, obj.pen_points)
            hd = obj.distance(self._hand_points(P))
            pen = (pen + (-hd).clamp(min=0).sum(-1)).reshape(cfg.batch, k)
        best = pen.argmin(1) + torch.arange(cfg.batch, device=self.device) * k
        self.last_parts = target
        self.last_anchor = torch.tensor(np.asarray(starts), device=self.device, dtype=self.dtype)[best]
        return g[best]

    # --- the loop ------------------------------------------------------------------------------
    def _schedule(self, it: int, steps: int) -> tuple[float, float, float]:
        """(step multiplier, temperature, contact switch probability) at step `it`."""
        cfg = self.cfg
        if cfg.schedule == "absolute":
            return (cfg.step_decay ** (it // cfg.step_decay_every), cfg.temp0 * cfg.temp_decay ** (it // cfg.temp_decay_every),
                    cfg.switch_p)
        f = it / max(1, steps - 1)
        return cfg.step_end ** f, cfg.temp0 * (cfg.temp_end / cfg.temp0) ** f, cfg.switch_p * (cfg.switch_p_end / cfg.switch_p) ** f

    def run(self, asset, seed: int = 0, steps: int | None = None, log_every: int = 0,
            parts: list[int] | None = None) -> dict:
        """Optimise one batch on `asset` (init="parts": aimed at `parts`, default all graspable)."""
        cfg = self.cfg
        steps = cfg.steps if steps is None else steps
        rng = np.random.default_rng(seed)
        gen = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
        obj = self.object_field(asset)
        t0 = time.perf_counter()
        g = self.initial(asset, rng, obj, parts)
        anchor = self.last_anchor
        B, C = g.shape[0], len(self.cand_link)
        cidx = torch.randint(0, C, (B, cfg.n_contacts), generator=gen).to(self.device)
        scale = torch.tensor([cfg.step_pos] * 3 + [cfg.step_rot] * 3 + [cfg.step_joint] * self.spec.n_joints,
                             device=self.device, dtype=self.dtype)
        ema = torch.zeros_like(g)

        def eval_(gg, cc, rows=None):
            gg = gg.detach().requires_grad_(True)
            e = self.energy(gg, cc, obj, None if anchor is None or rows is None else anchor[rows])
            grad, = torch.autograd.grad(e["total"].sum(), gg)
            return gg.detach(), {k: v.detach() for k, v in e.items()}, grad

        g, E, grad = eval_(g, cidx, torch.arange(B, device=self.device))
        E0 = E["total"].clone()
        history = []
        n_eval = B
        active = torch.ones(B, dtype=torch.bool, device=self.device)
        done_at = np.full(B, steps)
        for it in range(steps):
            if cfg.early_stop:
                active &= ~self.passes(E)
                done_at[(~active).cpu().numpy() & (done_at == steps)] = it
                if not bool(active.any()):
                    break
            a = active.nonzero(as_tuple=True)[0]
            step_mult, temp, switch_p = self._schedule(it, steps)
            ga, ca, Ea = g[a], cidx[a], {k: v[a] for k, v in E.items()}
            ema[a] = cfg.ema * ema[a] + (1 - cfg.ema) * grad[a] ** 2
            g_new = ga - step_mult * scale * grad[a] / (ema[a].sqrt() + 1e-6)
            n = len(a)
            switch = torch.rand(n, cfg.n_contacts, generator=gen).to(self.device) < switch_p
            c_new = torch.where(switch, torch.randint(0, C, (n, cfg.n_contacts), generator=gen).to(self.device), ca)
            g_new, E_new, grad_new = eval_(g_new, c_new, a)
            n_eval += n
            dE = (Ea["total"] - E_new["total"]).clamp(max=0)
            accept = torch.rand(n, generator=gen).to(self.device) < torch.exp(dE / temp)
            g[a] = torch.where(accept[:, None], g_new, ga)
            cidx[a] = torch.where(accept[:, None], c_new, ca)
            grad[a] = torch.where(accept[:, None], grad_new, grad[a])
            for k in E:
                E[k][a] = torch.where(accept, E_new[k], Ea[k])
            if log_every and (it % log_every == 0 or it == steps - 1):
                history.append({"step": it, "mean_total": float(E["total"].mean()), "min_total": float(E["total"].min()),
                                "accept": float(accept.float().mean()), "active": n})
        # joints inside limits, rotation vectors with angle <= pi
        g = g.clone()
        g[:, 6:] = torch.maximum(torch.minimum(g[:, 6:], self.hi), self.lo)
        g = _rotation_within_pi(g)
        wall = time.perf_counter() - t0
        gates = self.passes(E).cpu().numpy()
        with torch.no_grad():
            xc = self._contact_points(self.th.link_poses(g), cidx).cpu().numpy().astype(np.float64)
        Enp = {k: v.cpu().numpy().astype(np.float64) for k, v in E.items()}
        ok = (Enp["pen"] < cfg.max_pen) & (Enp["spen"] < cfg.max_spen) & (Enp["pen_depth"] < cfg.max_pen_depth)
        return {"grasps": g.cpu().numpy().astype(np.float64), "energy": Enp, "energy_init": E0.cpu().numpy(),
                "contacts": cidx.cpu().numpy(), "contact_points": xc, "selected": ok, "gates": gates, "parts": self.last_parts,
                "converged_at": done_at, "wall_time": wall, "n_energy_evals": n_eval, "history": history}


def _rotation_within_pi(g: torch.Tensor) -> torch.Tensor:
    """A copy of grasp vectors g (B, D) with each wrist rotation vector rewritten with angle <= pi
    (the action space's range; the optimiser's steps may wind it past)."""
    g = g.detach().clone()
    R = axis_angle_to_matrix(g[:, 3:6]).cpu().double().numpy()
    g[:, 3:6] = torch.tensor(Rot.from_matrix(R).as_rotvec(), dtype=g.dtype, device=g.device)
    return g


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-8:
        perp = np.eye(3)[np.argmin(np.abs(a))]
        v = np.cross(a, perp)
        v /= np.linalg.norm(v)
        return 2 * np.outer(v, v) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)
