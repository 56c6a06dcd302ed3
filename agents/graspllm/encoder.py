"""Point-BERT-style point encoder: FPS centres + kNN groups -> mini-PointNet tokens -> transformer.

The paper (section 4.1) encodes 8192 points into 512 tokens x 384 with Point-BERT. No pretrained point
encoder ships in any package, so `pretrain.py` trains this one here (Point-MAE masked modelling) and it
stays frozen afterwards. Input points are in the object frame divided by the cloud's scale (max point
radius), so they lie in the unit ball; the scale itself reaches the LLM as the scale token.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from mg_env.cli import arg, int_at_least


@dataclass
class EncoderConfig:
    """The encoder's shape; its fields are also agents.graspllm.pretrain's flags (`arg`)."""

    n_points: int = arg(2048, "points read from the 8192 of an observation (a uniform subsample: the first n)",
                        type=int_at_least(1))
    n_groups: int = arg(64, "FPS centres = point tokens handed to the LLM", type=int_at_least(1))
    group_size: int = arg(32, "kNN points per centre (n_groups * group_size ~ n_points covers the cloud)",
                          type=int_at_least(1))
    width: int = arg(256, "token width (paper: 384)", type=int_at_least(1))
    depth: int = arg(4, "transformer blocks (Point-BERT: 12)", type=int_at_least(1))
    heads: int = arg(4, "attention heads (must divide width)", type=int_at_least(1))

    def to_dict(self) -> dict:
        return asdict(self)


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """Indices (B, m) of m farthest-point-sampled points of xyz (B, N, 3); starts at point 0 (deterministic)."""
    B, N, _ = xyz.shape
    idx = torch.zeros(B, m, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device)
    far = torch.zeros(B, dtype=torch.long, device=xyz.device)
    ar = torch.arange(B, device=xyz.device)
    for i in range(m):
        idx[:, i] = far
        d = ((xyz - xyz[ar, far][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        far = dist.argmax(-1)
    return idx


def group_points(xyz: torch.Tensor, n_groups: int, group_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(centres (B, G, 3), local patches (B, G, k, 3) relative to their centre)."""
    ar = torch.arange(xyz.shape[0], device=xyz.device)[:, None]
    centres = xyz[ar, farthest_point_sample(xyz, n_groups)]
    knn = torch.cdist(centres, xyz).topk(group_size, dim=-1, largest=False).indices  # (B, G, k)
    patches = xyz[ar[:, :, None], knn] - centres[:, :, None]
    return centres, patches


class MiniPointNet(nn.Module):
    """Point-BERT's patch embedding: shared MLP, max-pool, concat the pooled feature, MLP, max-pool."""

    def __init__(self, width: int):
        super().__init__()
        self.first = nn.Sequential(nn.Linear(3, 64), nn.GELU(), nn.Linear(64, 128))
        self.second = nn.Sequential(nn.Linear(256, 256), nn.GELU(), nn.Linear(256, width))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:  # (..., k, 3) -> (..., width)
        f = self.first(patches)
        g = f.max(-2, keepdim=True).values.expand_as(f)
        return self.second(torch.cat([f, g], -1)).max(-2).values


class PointEncoder(nn.Module):
    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.embed = MiniPointNet(cfg.width)
        self.pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, cfg.width))
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 4 * cfg.width, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)

    def prepare(self, points: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """Object-frame points (B, N>=n_points, 3) in metres -> the first n_points divided by the scale."""
        if points.shape[1] < self.cfg.n_points:
            raise ValueError(f"point encoder needs >= {self.cfg.n_points} points, got {points.shape[1]}")
        pts = points[:, : self.cfg.n_points]
        if scale is None:
            scale = pts.norm(dim=-1).amax(-1)
        return pts / scale.reshape(-1, 1, 1).clamp_min(1e-6)

    def centre_index(self, xyz: torch.Tensor) -> torch.Tensor:
        """Indices (B, n_groups) into the normalised points xyz (B, N, 3) of the point tokens' centres, in
        token order: the same FPS as `forward` (deterministic), so token i is the group around xyz[idx[i]]."""
        return farthest_point_sample(xyz, self.cfg.n_groups)

    def encode_groups(self, centres: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        x = self.embed(patches) + self.pos(centres)
        return self.norm(self.blocks(x))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        """Normalised points (B, N, 3) -> tokens (B, n_groups, width)."""
        centres, patches = group_points(xyz, self.cfg.n_groups, self.cfg.group_size)
        return self.encode_groups(centres, patches)


class MAEDecoder(nn.Module):
    """Point-MAE's light decoder: visible tokens + mask tokens (with all centres' positions) -> masked patches."""

    def __init__(self, cfg: EncoderConfig, depth: int = 2):
        super().__init__()
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
        self.pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, cfg.width))
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 4 * cfg.width, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.head = nn.Linear(cfg.width, 3 * cfg.group_size)
        self.k = cfg.group_size

    def forward(self, vis_tokens: torch.Tensor, vis_centres: torch.Tensor, mask_centres: torch.Tensor) -> torch.Tensor:
        B, M = mask_centres.shape[:2]
        x = torch.cat([vis_tokens + self.pos(vis_centres), self.mask_token.expand(B, M, -1) + self.pos(mask_centres)], 1)
        x = self.blocks(x)[:, -M:]
        return self.head(x).reshape(B, M, self.k, 3)


def chamfer_l2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric mean squared Chamfer distance between point sets a, b (..., k, 3)."""
    d = torch.cdist(a, b) ** 2
    return d.min(-1).values.mean() + d.min(-2).values.mean()
