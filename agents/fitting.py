"""Point-cloud checks and fits of a proposed grasp, for agents that pick or fix their proposals with the
observation only (never the mesh, never the physics): back a hand off until it clears the cloud, rank
candidates by how well they sit on it (retrieval's transfers, the cvae's samples), and fit proposals on
the cloud by a short batched torch optimisation (`fit_grasps`; the `fitted` agent wraps any agent with it).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from scipy.spatial import cKDTree

from mg_env.grasp import Grasp
from mg_env.hands.surface import hand_points
from mg_env.metrics import points_in_hand_depth_cm

BACKOFF_STEP = 0.005  # m: finer than the fingers' ~2 cm thickness, coarse enough for a few checks
BACKOFF_MAX = 0.03  # m: beyond 3 cm the fingers no longer reach the surface the proposal touched
BACKOFF_TOL = 0.2  # cm: the env forgives small initial penetration; 2 mm leaves margin below its limit
# fit_cost = mean finger gap (cm) + PEN_WEIGHT x penetration beyond BACKOFF_TOL (cm). 10: the env
# fails a grasp for initial penetration, while closing the fingers can make up a gap; 1 mm too deep
# weighs like 1 cm of gap.
PEN_WEIGHT = 10.0


def depth_cm(grasp: Grasp, points: np.ndarray) -> float:
    """Deepest observed object point inside the hand's collision geoms (cm)."""
    spec = grasp.spec
    return points_in_hand_depth_cm(spec, spec.link_poses(grasp.to_matrix(), grasp.joints), points)


def back_off(grasp: Grasp, points: np.ndarray) -> Grasp:
    """The grasp moved back along its approach axis in BACKOFF_STEP steps until no observed point
    lies deeper than BACKOFF_TOL inside the hand; unchanged when even BACKOFF_MAX does not clear."""
    spec = grasp.spec
    a = grasp.to_matrix()[:3, :3] @ np.asarray(spec.approach)
    for k in range(int(round(BACKOFF_MAX / BACKOFF_STEP)) + 1):
        g = Grasp(spec.name, grasp.position - a * BACKOFF_STEP * k, grasp.rotation, grasp.joints)
        if depth_cm(g, points) <= BACKOFF_TOL:
            return g
    return grasp


def fit_cost(grasp: Grasp, points: np.ndarray, tree: cKDTree | None = None) -> float:
    """How well a grasp sits on an observed cloud: mean over fingers of the finger's smallest
    distance to the cloud (cm) + PEN_WEIGHT * penetration beyond BACKOFF_TOL (cm). Lower is better."""
    spec = grasp.spec
    tree = tree or cKDTree(np.asarray(points, np.float64))
    poses = spec.link_poses(grasp.to_matrix(), grasp.joints)
    gaps = [100.0 * d for _, _, d in filter(None, finger_gaps(spec, poses, tree))]
    depth = points_in_hand_depth_cm(spec, poses, points)
    return float(np.mean(gaps) + PEN_WEIGHT * max(0.0, depth - BACKOFF_TOL))


def finger_gaps(spec, poses: dict[str, np.ndarray], tree: cKDTree) -> list[tuple[np.ndarray, int, float] | None]:
    """Per finger of `spec.fingers`, in order: (its surface point nearest the cloud, the index of the
    cloud point nearest it, their distance in m); None for a finger without surface points."""
    hp = hand_points(spec)
    rows, owner = _finger_rows(spec)
    if len(rows) == 0:
        return [None] * len(spec.fingers)
    surface = hp.posed(poses)[rows]  # only the fingers' points are queried (the palm's are not needed)
    dist, idx = tree.query(surface)
    out = []
    for k in range(len(spec.fingers)):
        mine = np.flatnonzero(owner == k)
        if len(mine) == 0:
            out.append(None)
            continue
        j = mine[np.argmin(dist[mine])]
        out.append((surface[j], int(idx[j]), float(dist[j])))
    return out


@lru_cache(maxsize=None)
def _finger_rows(spec) -> tuple[np.ndarray, np.ndarray]:
    """The rows of hand_points(spec) on a finger, and which finger (index into spec.fingers) owns each:
    computed once per hand (matching link names per call cost ~5 ms, a third of a refiner episode's
    overhead outside env.step)."""
    hp = hand_points(spec)
    names = np.asarray(hp.link_names)[hp.link_index]
    owner = np.full(len(names), -1)
    for k, links in enumerate(spec.fingers.values()):
        owner[np.isin(names, links) & (owner < 0)] = k
    rows = np.flatnonzero(owner >= 0)
    return rows, owner[rows]


def best_fit(grasps: list[Grasp], points: np.ndarray) -> Grasp:
    """The grasp of lowest fit_cost (the first of equals: callers pass their preferred order)."""
    if len(grasps) == 1:
        return grasps[0]
    tree = cKDTree(np.asarray(points, np.float64))
    return grasps[int(np.argmin([fit_cost(g, points, tree) for g in grasps]))]


# --- fitting a proposal on the observed cloud (batched torch optimisation) --------------------------
# Energy of a grasp vector g on the observed cloud (distances in cm, so the weights compare 1 cm with 1 cm):
#   E(g) = sum over touching fingers of the finger's gap to its contact point          (contact, W = 1)
#        + PEN_WEIGHT * sum over cloud points of their depth inside the hand's geoms    (cloud in hand)
#        + PEN_WEIGHT * sum over hand points of their depth behind the cloud's surface  (hand in object)
#        + PRIOR_WEIGHT * (|dp| / PRIOR_POS_CM)^2 + (|dr| / PRIOR_ROT)^2 + sum (dq / range / PRIOR_JOINT)^2
# minimised by Adam for FIT_STEPS steps from the proposal, joints clamped to their limits after each step;
# the lowest-energy iterate is kept. PEN_WEIGHT (above): the same trade as the ranking cost, a millimetre
# too deep weighs like a centimetre of gap, since the env fails initial penetration and closing makes up a gap.
CONTACT_REACH_CM = 3.0  # cm: a finger whose nearest surface point is this close to the cloud in the proposal is
#                         assumed to touch and is pulled on; farther ones are deliberately off the object (a pinch)
PRIOR_WEIGHT = 0.25  # against the contact pull of 1 per cm, the prior's gradient 2 w x / PRIOR_POS_CM^2 balances it at
#                      x = 2 cm: finger gaps up to ~2 cm close, a direction without pull or push stays put
PRIOR_POS_CM = 1.0  # cm: wrist moves of ~1 cm are what a transfer / sample is off by (retrieval's back-off is <= 3 cm)
PRIOR_ROT = 0.1  # rad (~6 deg): a wrist turn of this size moves a fingertip ~1 cm at a 10 cm reach
PRIOR_JOINT = 0.1  # fraction of a joint's range: 10 % moves a fingertip ~1 cm, like the wrist terms
FIT_STEPS = 40  # Adam steps: at the learning rates below the wrist can travel 4 cm, twice a 1-2 cm push out
LR_POS = 0.001  # m per step (Adam moves each value by about its lr): 1 mm, 1/5 of the back-off step
LR_ROT = 0.01  # rad per step: 1 mm at a 10 cm reach, like LR_POS
LR_JOINT = 0.01  # fraction of each joint's range per step (Panda: 0.8 mm of width; Allegro: ~0.02 rad)
NN_REFRESH = 5  # steps between recomputing the nearest cloud points (the hand moves <= ~5 mm meanwhile)
INSIDE_RADIUS_CM = 3.0  # cm: a hand point counts as behind the cloud's surface only within this of its nearest
#                         cloud point (farther, the nearest point's normal says nothing; e.g. across a thin plate)
INSIDE_NEIGHBOURS = 4  # a hand point is behind the surface only if behind each of its 4 nearest cloud points'
#                       planes: beside a cube's edge, the top face's nearest point alone says "inside"
MESH_PLANES = 256  # face planes kept per convex mesh geom: all of the Panda palm's 200; of an Allegro fingertip's 1342,
#                    farthest-point sampled by normal: a superset polytope, so depths are over- (never under-)
#                    estimated, by <= 0.14 mm (64 planes: the Panda's depths off by up to 9 mm)
GEOM_KINDS = ("box", "sphere", "capsule", "cylinder", "mesh")  # metrics.geometry.geom_signed_distance's types
PAIR_MARGIN = 0.01  # m: a point within a geom's bounding sphere + this is tested against it until the next
#                     NN_REFRESH (the hand moves < ~5 mm in NN_REFRESH steps)
FIT_CPU_THREADS = 1  # the fit's tensors are small (<= ~1e5 values): on a CPU, more threads only synchronise (2 threads
#                     took 5x the CPU time of 1 on a shared 2-core machine, for the same wall time or worse)
SD_EPS = 1e-12  # m^2 under square roots: finite gradients at zero distance


@lru_cache(maxsize=None)
def fit_device():
    """The device of every fit, chosen once: the GPU when there is one, else the CPU."""
    from mg_env.hands.fk import default_device

    return default_device()


class TorchHandVolume:
    """The hand's collision geoms (metrics.geometry.hand_geoms: one source of truth with the numpy depth
    check) as batched torch signed distances, posed by TorchHand link poses."""

    def __init__(self, spec, device, dtype=torch.float32):
        from mg_env.hands.fk import TorchHand
        from mg_env.metrics.geometry import hand_geoms

        self.fk = TorchHand(spec, device=device, dtype=dtype)
        geoms = hand_geoms(spec)
        kw = dict(device=device, dtype=dtype)
        self.link = torch.as_tensor([self.fk.link_names.index(g.link) for g in geoms], device=device)
        self.pose = torch.as_tensor(np.stack([g.pose for g in geoms]), **kw)
        self.size = torch.as_tensor(np.stack([np.resize(np.asarray(g.size, np.float64), 3) for g in geoms]), **kw)
        self.kind = torch.as_tensor([GEOM_KINDS.index(g.type) for g in geoms], device=device)
        self.radius = torch.as_tensor([g.radius for g in geoms], **kw)
        meshes = [k for k, g in enumerate(geoms) if g.type == "mesh"]
        self.mesh_slot = torch.zeros(len(geoms), dtype=torch.long, device=device)
        self.mesh_slot[meshes] = torch.arange(len(meshes), device=device)
        self.planes = [torch.as_tensor(_plane_subset(geoms[k].planes, MESH_PLANES), **kw) for k in meshes]
        self.box = [torch.tensor(np.array(geoms[k].box), **kw) for k in meshes]  # copies: the cached boxes are read-only

    def near_pairs(self, poses: torch.Tensor, x: torch.Tensor, margin: float,
                   tree: cKDTree | None = None) -> tuple[torch.Tensor, ...]:
        """(candidate, geom, point) index triples of the points x (M, 3) within a geom's bounding sphere
        + `margin` (m), the hand posed by `poses` (B, L, 4, 4): the only points that can be inside a geom
        while the hand moves less than `margin` (most of a cloud is far from most geoms). `tree`: a
        cKDTree of x, if the caller has one."""
        with torch.no_grad():
            c = (poses[:, self.link] @ self.pose)[..., :3, 3]  # (B, G, 3) geom origins
            B, G = c.shape[:2]
            tree = tree or cKDTree(x.cpu().double().numpy())
            r = (self.radius + margin).repeat(B).cpu().double().numpy()
            hits = tree.query_ball_point(c.reshape(B * G, 3).cpu().double().numpy(), r)
            bg = np.repeat(np.arange(B * G), [len(h) for h in hits])
            m = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]) if len(bg) else np.zeros(0, np.int64)
            bg, m = torch.as_tensor(bg, device=x.device), torch.as_tensor(m, device=x.device)
            return bg // G, bg % G, m

    def pair_signed_distance(self, poses: torch.Tensor, x: torch.Tensor, b: torch.Tensor, g: torch.Tensor,
                             m: torch.Tensor) -> torch.Tensor:
        """(P,) signed distance (m, negative inside) of point x[m] to geom g of candidate b's posed hand,
        per index triple (near_pairs); exact for primitives, a lower bound inside meshes (MESH_PLANES)."""
        T = (poses[:, self.link] @ self.pose)[b, g]  # (P, 4, 4): B x G products, then gathered
        p = torch.einsum("pji,pj->pi", T[:, :3, :3], x[m] - T[:, :3, 3])  # point in the geom's frame
        s = self.size[g]
        sd = torch.zeros(len(m), dtype=x.dtype, device=x.device)
        kind = self.kind[g]
        for k, name in enumerate(GEOM_KINDS):
            sel = torch.nonzero(kind == k).flatten()
            if len(sel) == 0:
                continue
            q, r = p[sel], s[sel]
            if name == "box":
                e = q.abs() - r
                d = _norm(e.clamp(min=0)) + e.max(-1).values.clamp(max=0)
            elif name == "sphere":
                d = _norm(q) - r[:, 0]
            elif name == "capsule":
                axis = torch.zeros_like(q)
                axis[:, 2] = torch.maximum(torch.minimum(q[:, 2], r[:, 1]), -r[:, 1])
                d = _norm(q - axis) - r[:, 0]
            elif name == "cylinder":
                e = torch.stack([_norm(q[:, :2]) - r[:, 0], q[:, 2].abs() - r[:, 1]], -1)
                d = e.max(-1).values.clamp(max=0) + _norm(e.clamp(min=0))
            else:
                d = torch.zeros(len(sel), dtype=x.dtype, device=x.device)
                slot = self.mesh_slot[g[sel]]
                for j in range(len(self.planes)):  # per mesh geom: one (n, 3) x (3, K) product, no gathered planes
                    mine = torch.nonzero(slot == j).flatten()
                    if len(mine) == 0:
                        continue
                    qj, box = q[mine], self.box[j]
                    dj = (qj @ self.planes[j][:, :3].T - self.planes[j][:, 3]).max(-1).values
                    d = d.index_put((mine,), torch.maximum(dj, torch.maximum(box[0] - qj, qj - box[1]).max(-1).values))
            sd = sd.index_put((sel,), d)
        return sd


def _norm(v: torch.Tensor) -> torch.Tensor:
    return torch.sqrt((v * v).sum(-1) + SD_EPS)


def _plane_subset(planes: np.ndarray, k: int) -> np.ndarray:
    """k of a convex hull's face planes, farthest-point sampled by normal (all of them when there are fewer)."""
    if len(planes) <= k:
        return planes
    chosen = [0]
    d = np.linalg.norm(planes[:, :3] - planes[0, :3], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(planes[:, :3] - planes[chosen[-1], :3], axis=1))
    return planes[chosen]


@lru_cache(maxsize=None)
def hand_volume(hand: str) -> TorchHandVolume:
    """The torch FK + collision geoms of a hand on the fit device, built once per hand."""
    from mg_env.hands import get_hand

    return TorchHandVolume(get_hand(hand), fit_device())


def fit_grasps(grasps: list[Grasp], points: np.ndarray, normals: np.ndarray,
               targets: list[dict[str, np.ndarray] | None] | None = None) -> list[Grasp]:
    """Each proposal fitted on the observed cloud (the energy above; the cloud only: never the mesh or the
    physics). `targets` (optional, one per grasp): finger name -> (K, 3) points of the region it should
    touch; a finger absent from a given dict is not pulled. Without targets, the fingers within
    CONTACT_REACH_CM of the cloud are pulled onto it. A fit that leaves an observed point deeper inside the
    hand than the proposal did (`depth_cm`) is discarded: that proposal is returned unchanged."""
    if targets is not None and len(targets) != len(grasps):
        raise ValueError(f"fit_grasps: {len(targets)} targets for {len(grasps)} grasps")
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, np.float64).reshape(-1, 3)
    if len(pts) == 0 or nrm.shape != pts.shape:
        raise ValueError(f"fit_grasps: points {pts.shape} and normals {nrm.shape} must be the same non-empty (N, 3)")
    out: list[Grasp | None] = [None] * len(grasps)
    threads = torch.get_num_threads()
    if fit_device().type == "cpu":
        torch.set_num_threads(FIT_CPU_THREADS)
    try:
        for hand in sorted({g.hand for g in grasps}):
            rows = [k for k, g in enumerate(grasps) if g.hand == hand]
            fitted = _fit_hand(hand, [grasps[k] for k in rows], pts, nrm,
                               None if targets is None else [targets[k] for k in rows])
            for k, g in zip(rows, fitted):
                out[k] = g if depth_cm(g, pts) <= depth_cm(grasps[k], pts) else grasps[k]
    finally:
        torch.set_num_threads(threads)
    return out


def _fit_hand(hand: str, grasps: list[Grasp], pts: np.ndarray, nrm: np.ndarray,
              targets: list[dict[str, np.ndarray] | None] | None) -> list[Grasp]:
    """The torch optimisation of one hand's proposals (one batch)."""
    from scipy.spatial.transform import Rotation

    vol = hand_volume(hand)
    spec, fk, dev, dt = vol.fk.spec, vol.fk, vol.fk.device, vol.fk.dtype
    g0 = torch.as_tensor(np.stack([g.to_vector() for g in grasps]), dtype=dt, device=dev)
    B = g0.shape[0]
    lim = torch.as_tensor(spec.joint_limits, dtype=dt, device=dev)
    span = (lim[:, 1] - lim[:, 0]).clamp(min=1e-6)
    cloud = torch.as_tensor(pts, dtype=dt, device=dev)
    c_pts, c_nrm = cloud, torch.as_tensor(nrm, dtype=dt, device=dev)
    tree = cKDTree(pts)  # nearest neighbours on the CPU: ~50x faster than a dense torch.cdist there
    rows, owner = _finger_rows(spec)
    rows_t, owner_t = torch.as_tensor(rows, device=dev), torch.as_tensor(owner, device=dev)
    n_fingers = len(spec.fingers)
    finger_rows = [rows_t[owner_t == f] for f in range(n_fingers)]
    fingers = list(spec.fingers)

    regions = _regions(targets, B, fingers, c_pts, dt, dev)

    def pairs(S: torch.Tensor, first: bool, active: torch.Tensor):
        """No-grad nearest neighbours: per (candidate, finger) its surface row and target point nearest;
        per hand point its nearest fit-cloud point and normal."""
        with torch.no_grad():
            d_k, i_k = tree.query(S.cpu().double().numpy(), INSIDE_NEIGHBOURS)  # (B, N, k)
            d_all = torch.as_tensor(d_k[..., 0], dtype=dt, device=dev)
            i_k = torch.as_tensor(i_k, device=dev)
            i_all = i_k[..., 0]
            f_row = torch.zeros(B, n_fingers, dtype=torch.long, device=dev)
            f_tgt = torch.zeros(B, n_fingers, 3, dtype=dt, device=dev)
            f_gap = torch.full((B, n_fingers), float("inf"), dtype=dt, device=dev)
            for b in range(B):
                for f in range(n_fingers):
                    mine = finger_rows[f]
                    if len(mine) == 0:
                        continue
                    R = regions[b][f]
                    if R is None:
                        continue
                    if R is c_pts:  # the whole fit cloud: the hand points' nearest neighbours above
                        k = int(torch.argmin(d_all[b, mine]))
                        f_row[b, f], f_tgt[b, f], f_gap[b, f] = mine[k], c_pts[i_all[b, mine[k]]], d_all[b, mine[k]]
                        continue
                    d, j = torch.cdist(S[b, mine], R).min(-1)
                    k = int(torch.argmin(d))
                    f_row[b, f], f_tgt[b, f], f_gap[b, f] = mine[k], R[j[k]], d[k]
            if first:
                # assumed to touch: the finger has a target region, and (without targets) is within reach
                active = torch.isfinite(f_gap) & ((f_gap * 100 <= CONTACT_REACH_CM) | torch.as_tensor(
                    [targets is not None and targets[b] is not None for b in range(B)], device=dev)[:, None])
            return f_row, f_tgt, active, c_pts[i_k], c_nrm[i_k], d_all

    def energy(g: torch.Tensor, nn, geom_pairs) -> torch.Tensor:
        f_row, f_tgt, active, c_near, n_near, _ = nn
        P = fk.link_poses(g)
        S = fk.surface_points(g, P)
        tip = S.gather(1, f_row[..., None].expand(B, n_fingers, 3))
        contact = (100 * _norm(tip - f_tgt) * active).sum(1)
        pb, pg, pm = geom_pairs
        depth = 100 * (-vol.pair_signed_distance(P, cloud, pb, pg, pm)).clamp(min=0)  # a point in 2 geoms counts twice
        cloud_in = torch.zeros(B, dtype=dt, device=dev).index_add(0, pb, depth)
        off = S[:, :, None] - c_near  # (B, N, k, 3) to the k nearest cloud points
        height = (off * n_near).sum(-1).max(-1).values  # behind the surface only if behind all k of them
        behind = (-height).clamp(min=0) * (_norm(off[:, :, 0]) * 100 <= INSIDE_RADIUS_CM)
        hand_in = (100 * behind).sum(1)
        d = g - g0
        prior = ((100 * d[:, :3]).pow(2).sum(1) / PRIOR_POS_CM ** 2 + d[:, 3:6].pow(2).sum(1) / PRIOR_ROT ** 2
                 + (d[:, 6:] / span / PRIOR_JOINT).pow(2).sum(1))
        return contact + PEN_WEIGHT * (cloud_in + hand_in) + PRIOR_WEIGHT * prior

    # g = g0 + lr * u with u optimised by Adam at step size 1: each value moves by about its own lr per step
    lr = torch.cat([torch.full((3,), LR_POS), torch.full((3,), LR_ROT), LR_JOINT * span.cpu()]).to(dev, dt)
    u = torch.zeros_like(g0, requires_grad=True)
    opt = torch.optim.Adam([u], lr=1.0)
    best, best_e = g0.clone(), torch.full((B,), float("inf"), dtype=dt, device=dev)
    nn = None
    for step in range(FIT_STEPS + 1):
        g = g0 + lr * u
        if step % NN_REFRESH == 0:
            with torch.no_grad():
                P = fk.link_poses(g.detach())
                S = fk.surface_points(g.detach(), P)
            nn = pairs(S, nn is None, None if nn is None else nn[2])
            geom_pairs = vol.near_pairs(P, cloud, PAIR_MARGIN, tree)
            with torch.no_grad():  # of those, only the points within PAIR_MARGIN of the geom itself
                keep = vol.pair_signed_distance(P, cloud, *geom_pairs) < PAIR_MARGIN
            geom_pairs = tuple(t[keep] for t in geom_pairs)
        e = energy(g, nn, geom_pairs)
        with torch.no_grad():
            better = e < best_e
            best[better], best_e[better] = g.detach()[better], e.detach()[better]
        if step == FIT_STEPS:
            break
        opt.zero_grad()
        e.sum().backward()
        opt.step()
        with torch.no_grad():  # joints back within their limits
            q = g0[:, 6:] + lr[6:] * u[:, 6:]
            u[:, 6:] = (torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0]) - g0[:, 6:]) / lr[6:]
    v = best.detach().cpu().double().numpy()
    out = []
    for row in v:
        rot = Rotation.from_rotvec(row[3:6]).as_rotvec()  # canonical: norm <= pi
        out.append(Grasp(spec.name, row[:3], rot, np.clip(row[6:], spec.joint_limits[:, 0], spec.joint_limits[:, 1])))
    return out


def _regions(targets, B: int, fingers: list[str], cloud: torch.Tensor, dt, dev) -> list[list[torch.Tensor | None]]:
    """Per candidate, per finger: the points its contact may land on (the fit cloud without targets)."""
    out = []
    for b in range(B):
        t = None if targets is None else targets[b]
        if t is None:
            out.append([cloud] * len(fingers))
            continue
        unknown = set(t) - set(fingers)
        if unknown:
            raise ValueError(f"fit_grasps: targets name fingers {sorted(unknown)}; this hand's: {fingers}")
        out.append([None if t.get(f) is None or len(t[f]) == 0 else
                    torch.as_tensor(np.asarray(t[f], np.float64).reshape(-1, 3), dtype=dt, device=dev) for f in fingers])
    return out
