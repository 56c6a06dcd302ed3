"""DexGraspNet-style grasp optimisation for dexterous hands (Allegro, Shadow), batched torch.

Energy (per hand of the batch), with DexGraspNet's weights (Wang et al., ICRA 2023, arXiv:2210.02697; github.com/PKU-EPIC/DexGraspNet):

    E = E_fc + W_DIS * E_dis + W_PEN * E_pen + W_SPEN * E_spen + W_JOINTS * E_joints

- E_fc: ||G c||^2 over the N_CONTACTS chosen contact points x_i with object normals c_i
  (G c = [sum c_i ; sum x_i x c_i]): force closure with frictionless normal forces.
- E_dis: sum_i |SDF_obj(x_i)| of the chosen contact points.
- E_pen: sum over object surface points of their depth inside the hand collision geometry (boxes
  exact; capsules/spheres exact; convex meshes and cylinders approximated by a fitted capsule),
  plus sum over hand surface points of their depth inside the object.
- E_spen: sum over keypoint pairs on links of different fingers of max(0, SPEN_MARGIN - dist).
- E_joints: hinge on the joint limits.

SDF_obj: the metrics' signed distance (`mg_env.metrics.object_query`: open3d's exact distance,
sign by a 3-ray vote) sampled once per object on a 64^3 grid around the
object (bounding box + 4 cm), trilinear interpolation with torch grid_sample (differentiable;
no CUDA-only SDF library needed); contact normals are the normalised SDF gradient.

Optimiser: RMSProp-like steps (per-dimension scale / sqrt(EMA of squared gradient)), step decayed
x0.95 every 50 steps; each contact index resampled with p = SWITCH_P per step; Metropolis accept /
reject with temperature T0 = 18 decayed x0.95 every 30 steps. Initialisation: hands on the object's
convex hull inflated by INIT_DIST (uniform range), palm facing the object, jittered orientation
(up to INIT_TILT rad) and joints. DexGraspNet runs 6000 steps on batches of ~500 on a GPU; the
defaults here (batch 64, 300 steps) are sized for a 2-core CPU (about 10-30 s per batch); CUDA
is used when present.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import trimesh

from mg_env.hands import HandSpec, get_hand
from mg_env.hands.fk import TorchHand, axis_angle_to_matrix
from mg_env.hands.surface import geom_mesh
from mg_env.metrics import object_query

from .contacts import load_candidates

W_DIS, W_PEN, W_SPEN, W_JOINTS = 100.0, 100.0, 10.0, 1.0
SPEN_MARGIN = 0.018  # m between keypoints of different fingers (DexGraspNet: 0.02)
GRID_RES = 64  # object SDF grid per axis
GRID_MARGIN = 0.04  # m around the object bounding box


@dataclass
class OptimConfig:
    batch: int = 64
    steps: int = 300
    n_contacts: int = 4
    step_pos: float = 0.004  # m per step (RMS-normalised), x0.95 every `step_decay_every`
    step_rot: float = 0.02  # rad per step
    step_joint: float = 0.03  # rad per step
    step_decay: float = 0.95
    step_decay_every: int = 50
    ema: float = 0.98  # EMA of squared gradients
    temp0: float = 18.0
    temp_decay: float = 0.95
    temp_decay_every: int = 30
    switch_p: float = 0.5  # per contact, per step
    init_dist: tuple[float, float] = (0.005, 0.03)  # m, grasp centre outside the convex hull
    init_tilt: float = 0.3  # rad, jitter of the approach direction
    init_joint_jitter: float = 0.1  # rad (Gaussian)
    init_close: tuple[float, float] = (0.2, 0.6)  # rad along the squeeze direction from the open pose
    n_object_points: int = 1024  # object surface points for E_pen
    n_hand_points: int = 512  # hand surface points checked against the object
    weights: dict = field(default_factory=lambda: {"dis": W_DIS, "pen": W_PEN, "spen": W_SPEN, "joints": W_JOINTS})
    # selection after optimisation (DexGraspNet: E_fc < 0.3, E_dis < 0.005, E_pen < 0.001); the
    # physics filter has the final word, these only drop hopeless candidates before simulation
    # With a few hundred steps E_fc / E_dis rarely reach DexGraspNet's thresholds, so by default
    # only penetration and self-penetration gate; set max_fc / max_dis to gate on them too.
    max_fc: float | None = None
    max_dis: float | None = None  # m, sum over contacts
    max_pen: float = 0.02  # sum of depths (m)
    max_spen: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


# Per-hand initial joint overrides: joint -> (low, high), sampled uniformly (thumb opposition).
INIT_JOINTS = {
    "allegro": {"joint_12.0": (0.9, 1.4), "joint_13.0": (0.2, 0.8)},
    "shadow": {"robot0:THJ4": (0.6, 1.0), "robot0:THJ3": (0.6, 1.1)},
}


def _capsule_from_points(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    c = v.mean(0)
    _, _, vt = np.linalg.svd(v - c, full_matrices=False)
    ax = vt[0]
    t = (v - c) @ ax
    perp = np.linalg.norm((v - c) - np.outer(t, ax), axis=1)
    r = float(np.percentile(perp, 90))
    half = max(0.0, (t.max() - t.min()) / 2 - r)
    mid = c + ax * (t.max() + t.min()) / 2
    return mid - ax * half, mid + ax * half, r


class HandGeometry:
    """Collision primitives of a hand for penetration depth: boxes and capsules, per link."""

    def __init__(self, spec: HandSpec, th: TorchHand):
        idx = {n: i for i, n in enumerate(th.link_names)}
        boxes, caps = [], []
        kps_link, kps = [], []
        for name, link in spec.tree.links.items():
            for g in link.geoms:
                if g.type == "box":
                    boxes.append((idx[name], np.linalg.inv(g.pose), g.size))
                    ax = int(np.argmax(g.size))
                    for s in (-0.6, 0.0, 0.6):
                        p = np.zeros(3)
                        p[ax] = s * g.size[ax]
                        kps.append((g.pose @ np.r_[p, 1])[:3])
                        kps_link.append(name)
                else:
                    if g.type in ("capsule", "sphere"):
                        r = float(g.size[0])
                        h = float(g.size[1]) if g.type == "capsule" else 0.0
                        a = (g.pose @ np.array([0, 0, -h, 1]))[:3]
                        b = (g.pose @ np.array([0, 0, h, 1]))[:3]
                    else:  # mesh / cylinder: fitted capsule of its (convex) mesh
                        a, b, r = _capsule_from_points(np.asarray(geom_mesh(g).vertices))
                    caps.append((idx[name], a, b, r))
                    for s in (0.0, 0.5, 1.0):
                        kps.append(a + s * (b - a))
                        kps_link.append(name)
        kw = dict(device=th.device, dtype=th.dtype)
        self.box_link = torch.tensor([b[0] for b in boxes], dtype=torch.long, device=th.device)
        self.box_inv = torch.tensor(np.stack([b[1] for b in boxes]), **kw) if boxes else torch.zeros(0, 4, 4, **kw)
        self.box_half = torch.tensor(np.stack([b[2] for b in boxes]), **kw) if boxes else torch.zeros(0, 3, **kw)
        self.cap_link = torch.tensor([c[0] for c in caps], dtype=torch.long, device=th.device)
        self.cap_a = torch.tensor(np.stack([c[1] for c in caps]), **kw) if caps else torch.zeros(0, 3, **kw)
        self.cap_b = torch.tensor(np.stack([c[2] for c in caps]), **kw) if caps else torch.zeros(0, 3, **kw)
        self.cap_r = torch.tensor([c[3] for c in caps], **kw)
        # self-penetration keypoints: pairs on links of different fingers (palm excluded)
        fingers = [spec.finger_of_link(l) for l in kps_link]
        self.kp_link = torch.tensor([idx[l] for l in kps_link], dtype=torch.long, device=th.device)
        self.kp = torch.tensor(np.stack(kps), **kw)
        f = np.array(fingers)
        real = np.isin(f, [k for k in spec.fingers])
        pair = (f[:, None] != f[None, :]) & real[:, None] & real[None, :]
        self.kp_pair = torch.tensor(np.triu(pair, 1), device=th.device)

    def depth(self, poses: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(B, P) deepest penetration of object points x (B, P, 3) into any hand geom (>= 0)."""
        out = torch.zeros(x.shape[:2], dtype=x.dtype, device=x.device)
        if len(self.box_link):
            T = poses[:, self.box_link] @ torch.linalg.inv(self.box_inv)  # (B, G, 4, 4) geom in object
            R, t = T[..., :3, :3], T[..., :3, 3]
            local = torch.einsum("bgji,bgpj->bgpi", R, x[:, None] - t[:, :, None])  # R^T (x - t)
            d = (self.box_half[None, :, None] - local.abs()).min(-1).values  # >0 inside
            out = torch.maximum(out, d.clamp(min=0).max(1).values)
        if len(self.cap_link):
            T = poses[:, self.cap_link]
            R, t = T[..., :3, :3], T[..., :3, 3]
            a = torch.einsum("bgij,gj->bgi", R, self.cap_a) + t
            b = torch.einsum("bgij,gj->bgi", R, self.cap_b) + t
            ab = b - a
            ap = x[:, None] - a[:, :, None]  # (B, G, P, 3)
            s = ((ap * ab[:, :, None]).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)[..., None]).clamp(0, 1)
            dist = (ap - s[..., None] * ab[:, :, None]).norm(dim=-1)
            d = self.cap_r[None, :, None] - dist
            out = torch.maximum(out, d.clamp(min=0).max(1).values)
        return out

    def keypoints(self, poses: torch.Tensor) -> torch.Tensor:
        T = poses[:, self.kp_link]
        return torch.einsum("bkij,kj->bki", T[..., :3, :3], self.kp) + T[..., :3, 3]


class ObjectField:
    """Object SDF (outside > 0) and outward normals on a regular grid, trilinearly interpolated.

    The grid (GRID_RES^3 over the bounding box + GRID_MARGIN) is filled once per object with
    the metrics' signed distance (open3d's exact distance, sign by a 3-ray vote; needs a watertight
    mesh); normals are the normalised grid
    gradient. Outside the grid the distance to the grid box is added. Differentiable in x.
    """

    def __init__(self, asset, n_pen: int, device, dtype, seed: int = 0, res: int = 0):
        res = res or GRID_RES
        mesh = asset.mesh
        lo = mesh.bounds[0] - GRID_MARGIN
        hi = mesh.bounds[1] + GRID_MARGIN
        axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
        Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        q = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
        sdf = object_query(asset).signed_distance(q).reshape(res, res, res)
        gz, gy, gx = np.gradient(sdf, axes[2], axes[1], axes[0])
        nrm = np.stack([gx, gy, gz], 0)
        nrm /= np.linalg.norm(nrm, axis=0, keepdims=True) + 1e-9
        vol = np.concatenate([sdf[None], nrm], 0)[None]  # (1, 4, D=z, H=y, W=x)
        self.vol = torch.tensor(vol, device=device, dtype=dtype)
        self.lo = torch.tensor(lo, device=device, dtype=dtype)
        self.hi = torch.tensor(hi, device=device, dtype=dtype)
        pc = asset.point_cloud(max(n_pen, 256), seed=seed)
        self.pen_points = torch.tensor(pc.points[:n_pen], device=device, dtype=dtype)

    def sdf(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, K, 3) -> (signed distance (B, K), outward unit normal (B, K, 3))."""
        xc = torch.minimum(torch.maximum(x, self.lo), self.hi)
        outside = (x - xc).norm(dim=-1)
        u = 2 * (xc - self.lo) / (self.hi - self.lo) - 1
        B, K = x.shape[:2]
        out = torch.nn.functional.grid_sample(self.vol.expand(B, -1, -1, -1, -1), u.reshape(B, K, 1, 1, 3),
                                              mode="bilinear", align_corners=True)[..., 0, 0]  # (B, 4, K)
        n = out[:, 1:].transpose(1, 2)
        n = n / (n.norm(dim=-1, keepdim=True) + 1e-9)
        return out[:, 0] + outside, n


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
        self.hand_sel = torch.as_tensor(np.random.default_rng(0).choice(n_hp, min(self.cfg.n_hand_points, n_hp), replace=False),
                                        device=self.device)
        # grasp centre in the wrist frame: centroid of the finger candidates at a half-closed pose
        q = torch.tensor(self.spec.closed_pose(np.asarray(self.spec.open_pose), 0.4), **kw)
        g0 = torch.cat([torch.zeros(6, **kw), q])[None]
        P = self.th.link_poses(g0)
        pts = self._contact_points(P, torch.arange(len(self.cand_link), device=self.device)[None])
        self.centre = pts[0].mean(0).detach().cpu().numpy()

    def object_field(self, asset) -> ObjectField:
        key = asset.object_id
        cache = self.__dict__.setdefault("_fields", {})
        if key not in cache:
            cache[key] = ObjectField(asset, self.cfg.n_object_points, self.device, self.dtype)
        return cache[key]

    # --- geometry ------------------------------------------------------------------------------
    def _contact_points(self, poses: torch.Tensor, cidx: torch.Tensor) -> torch.Tensor:
        T = poses[:, self.cand_link][torch.arange(poses.shape[0], device=self.device)[:, None], cidx]  # (B, K, 4, 4)
        return (T[..., :3, :3] @ self.cand_p[cidx][..., None])[..., 0] + T[..., :3, 3]

    def energy(self, g: torch.Tensor, cidx: torch.Tensor, obj: ObjectField) -> dict[str, torch.Tensor]:
        w = self.cfg.weights
        P = self.th.link_poses(g)
        x = self._contact_points(P, cidx)
        d, n = obj.sdf(x)
        e_dis = d.abs().sum(-1)
        c = -n  # inward normals (the force direction on the object)
        force = c.sum(1)
        torque = torch.cross(x, c, dim=-1).sum(1)
        e_fc = (force ** 2).sum(-1) + (torque ** 2).sum(-1)
        B = g.shape[0]
        op = obj.pen_points[None].expand(B, -1, -1)
        e_pen = self.geom.depth(P, op).sum(-1)
        hp = self.th.surface_points(g, P)[:, self.hand_sel]
        hd, _ = obj.sdf(hp)
        e_pen = e_pen + (-hd).clamp(min=0).sum(-1)
        kp = self.geom.keypoints(P)
        dd = torch.cdist(kp, kp)
        e_spen = ((SPEN_MARGIN - dd).clamp(min=0) * self.geom.kp_pair).sum((-1, -2))
        q = g[:, 6:]
        e_j = ((q - self.hi).clamp(min=0) + (self.lo - q).clamp(min=0)).sum(-1)
        total = e_fc + w["dis"] * e_dis + w["pen"] * e_pen + w["spen"] * e_spen + w["joints"] * e_j
        return {"total": total, "fc": e_fc, "dis": e_dis, "pen": e_pen, "spen": e_spen, "joints": e_j}

    # --- initialisation --------------------------------------------------------------------------
    def initial(self, asset, rng: np.random.Generator) -> torch.Tensor:
        cfg, spec = self.cfg, self.spec
        hull = asset.mesh.convex_hull
        pts, faces = trimesh.sample.sample_surface(hull, cfg.batch, seed=int(rng.integers(2**31)))
        normals = hull.face_normals[faces]
        approach = np.asarray(spec.approach, dtype=np.float64)
        out = []
        lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
        for p, nrm in zip(pts, normals):
            # tilt the inward direction, then align the approach axis with it and roll randomly
            tilt = rng.normal(size=3)
            tilt -= tilt @ nrm * nrm
            tilt = tilt / (np.linalg.norm(tilt) + 1e-12) * rng.uniform(0, cfg.init_tilt)
            from scipy.spatial.transform import Rotation as Rot
            inward = Rot.from_rotvec(tilt).apply(-nrm)
            R_align = _align(approach, inward)
            R = Rot.from_rotvec(inward * rng.uniform(-np.pi, np.pi)).as_matrix() @ R_align
            dist = rng.uniform(*cfg.init_dist)
            t = p + nrm * dist - R @ self.centre
            q = np.asarray(spec.open_pose) + rng.uniform(*cfg.init_close) * np.asarray(spec.squeeze)
            q = q + rng.normal(0, cfg.init_joint_jitter, size=len(q))
            for jn, (a, b) in INIT_JOINTS.get(spec.name, {}).items():
                q[spec.joint_names.index(jn)] = rng.uniform(a, b)
            q = np.clip(q, lo, hi)
            out.append(np.concatenate([t, Rot.from_matrix(R).as_rotvec(), q]))
        return torch.tensor(np.stack(out), device=self.device, dtype=self.dtype)

    # --- the loop ------------------------------------------------------------------------------
    def run(self, asset, seed: int = 0, steps: int | None = None, log_every: int = 0) -> dict:
        cfg = self.cfg
        steps = cfg.steps if steps is None else steps
        rng = np.random.default_rng(seed)
        gen = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
        obj = self.object_field(asset)
        t0 = time.perf_counter()
        g = self.initial(asset, rng)
        B, C = g.shape[0], len(self.cand_link)
        cidx = torch.randint(0, C, (B, cfg.n_contacts), generator=gen).to(self.device)
        scale = torch.tensor([cfg.step_pos] * 3 + [cfg.step_rot] * 3 + [cfg.step_joint] * self.spec.n_joints,
                             device=self.device, dtype=self.dtype)
        ema = torch.zeros_like(g)

        def eval_(gg, cc):
            gg = gg.detach().requires_grad_(True)
            e = self.energy(gg, cc, obj)
            grad, = torch.autograd.grad(e["total"].sum(), gg)
            return gg.detach(), {k: v.detach() for k, v in e.items()}, grad

        g, E, grad = eval_(g, cidx)
        E0 = E["total"].clone()
        history = []
        n_eval = 1
        for it in range(steps):
            step_mult = cfg.step_decay ** (it // cfg.step_decay_every)
            temp = cfg.temp0 * cfg.temp_decay ** (it // cfg.temp_decay_every)
            ema = cfg.ema * ema + (1 - cfg.ema) * grad ** 2
            g_new = g - step_mult * scale * grad / (ema.sqrt() + 1e-6)
            switch = torch.rand(B, cfg.n_contacts, generator=gen).to(self.device) < cfg.switch_p
            c_new = torch.where(switch, torch.randint(0, C, (B, cfg.n_contacts), generator=gen).to(self.device), cidx)
            g_new, E_new, grad_new = eval_(g_new, c_new)
            n_eval += 1
            dE = (E["total"] - E_new["total"]).clamp(max=0)
            accept = torch.rand(B, generator=gen).to(self.device) < torch.exp(dE / temp)
            g = torch.where(accept[:, None], g_new, g)
            cidx = torch.where(accept[:, None], c_new, cidx)
            grad = torch.where(accept[:, None], grad_new, grad)
            E = {k: torch.where(accept, E_new[k], E[k]) for k in E}
            if log_every and (it % log_every == 0 or it == steps - 1):
                history.append({"step": it, "mean_total": float(E["total"].mean()), "min_total": float(E["total"].min()),
                                "accept": float(accept.float().mean())})
        # joints inside limits, rotation vectors with angle <= pi
        g = g.clone()
        g[:, 6:] = torch.maximum(torch.minimum(g[:, 6:], self.hi), self.lo)
        R = axis_angle_to_matrix(g[:, 3:6]).detach().cpu().double().numpy()
        from scipy.spatial.transform import Rotation as Rot
        g[:, 3:6] = torch.tensor(Rot.from_matrix(R).as_rotvec(), dtype=self.dtype, device=self.device)
        wall = time.perf_counter() - t0
        Enp = {k: v.cpu().numpy().astype(np.float64) for k, v in E.items()}
        ok = (Enp["pen"] < cfg.max_pen) & (Enp["spen"] < cfg.max_spen)
        if cfg.max_fc is not None:
            ok &= Enp["fc"] < cfg.max_fc
        if cfg.max_dis is not None:
            ok &= Enp["dis"] < cfg.max_dis
        return {"grasps": g.cpu().numpy().astype(np.float64), "energy": Enp, "energy_init": E0.cpu().numpy(),
                "contacts": cidx.cpu().numpy(), "selected": ok, "wall_time": wall, "n_energy_evals": n_eval * B,
                "history": history}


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
