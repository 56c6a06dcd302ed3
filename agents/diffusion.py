"""`diffusion`: a denoising diffusion grasp generator, the paper's SceneDiffuser baseline (Huang et al. 2023).

x      the CVAE's network vector of a grasp (agents.cvae.GraspCodec: wrist position / scale, 6-D
       rotation, joints in [-1, 1] by their limits, zero-padded), then standardised per hand by the
       train split's per-dimension mean and std (stored in the checkpoint), so that every real
       dimension has unit spread and the padding stays 0 (masked out of the loss).
c      the CVAE's condition encoder (PointNet(object points / scale), MLP(MiniLM(instruction)),
       one-hot(hand), log scale -> MLP): the same code (`GraspCVAE.condition`), its own weights.
v_theta(x_t, t, c)  a residual MLP whose blocks are modulated (FiLM) by c + an embedding of t; it
       predicts v = sqrt(alpha_bar) eps - sqrt(1 - alpha_bar) x_0 (Salimans & Ho 2022), from which
       both the clean vector and the noise follow. Why not DDPM's noise prediction: near t = T the
       clean vector it implies is (x_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar) with
       sqrt(alpha_bar) ~ 5e-5, so a 1 % error in eps is a 200-sigma error in x_0. The first
       checkpoint trained that way sampled grasps twice as spread as the data (val hand-point error
       22 cm); v is bounded at every t.
Training (agents.train_diffusion): masked MSE between the true and the predicted v, on a cosine
noise schedule of T steps. Sampling: DDIM (Song et al. 2021), a few deterministic steps (eta = 0)
from x_T ~ N(0, I) drawn with a torch generator seeded from the agent's rng, so that `seed` varies
the sample and equal seeds give equal grasps.

Several samples per request: `propose(obs, n)` (agents.common.DecodedSamples, shared with the cvae)
returns n different raw samples (one noise draw each), which the fitted wrapper (agents.fitted) fits
and ranks; the option `samples=n` keeps the best fit to the observed cloud (agents.fitting) instead.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mg_env.grasp import Grasp

from .base import Agent, register_agent
from .common import TEXT_DIM, DecodedSamples
from .cvae import GraspCodec, GraspCVAE, PointNet, mlp

COSINE_OFFSET = 0.008  # s of the cosine schedule (Nichol & Dhariwal 2021): keeps beta_0 from being ~0
MAX_BETA = 0.999  # the same paper's clip: the last steps would otherwise have beta = 1 (alpha_bar = 0)
# DDIM's predicted clean vector is clipped to this many train standard deviations: a real grasp lies
# within ~4 (the codec bounds rotations and joints to [-1, 1]); the clip keeps an early, poor
# prediction from throwing the trajectory off, and never binds on a sample of the data's range.
X0_CLIP = 5.0
# Sinusoidal features of t (sin and cos: 64 numbers), as transformers embed positions, with periods
# spread geometrically from 4 steps (shorter ones alias on integer steps) to 4 T (nearly linear in t).
TIME_FREQUENCIES = 32


def alpha_bars(T: int) -> torch.Tensor:
    """(T,) cumulative signal fractions alpha_bar_t of the cosine schedule, t = 0 .. T-1."""
    f = lambda u: math.cos((u / T + COSINE_OFFSET) / (1 + COSINE_OFFSET) * math.pi / 2) ** 2  # noqa: E731
    betas = [min(1 - f(t + 1) / f(t), MAX_BETA) for t in range(T)]
    return torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), 0).float()


def time_features(t: torch.Tensor, T: int) -> torch.Tensor:
    """(B,) integer steps -> (B, 2 * TIME_FREQUENCIES) sinusoids over periods from 4 to 4 T steps."""
    periods = torch.exp(torch.linspace(math.log(4.0), math.log(4.0 * T), TIME_FREQUENCIES, device=t.device))
    ang = t.float()[:, None] * (2 * math.pi / periods)[None]
    return torch.cat([ang.sin(), ang.cos()], -1)


class FiLMBlock(nn.Module):
    """h + MLP(LayerNorm(h) * (1 + scale) + shift), (scale, shift) from the condition (Perez et al. 2018)."""

    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.film = nn.Linear(width, 2 * width)
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, h: torch.Tensor, ct: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(ct).chunk(2, dim=-1)
        return h + self.mlp(self.norm(h) * (1 + scale) + shift)


class GraspDenoiser(nn.Module):
    """v_theta(x_t, t, c): the velocity of x_t (module docstring), given the step t and the condition c."""

    condition = GraspCVAE.condition  # the CVAE's condition encoder, over the same sub-modules below

    def __init__(self, n_hands: int, x_dim: int, T: int, width: int = 256, blocks: int = 4, point_width: int = 256,
                 text_width: int = 128):
        super().__init__()
        self.n_hands, self.x_dim, self.T = n_hands, x_dim, T
        self.points = PointNet(point_width)
        self.text = mlp([TEXT_DIM, text_width])
        self.cond = nn.Sequential(mlp([point_width + text_width + n_hands + 1, width, width]), nn.ReLU())
        self.time = nn.Sequential(nn.Linear(2 * TIME_FREQUENCIES, width), nn.SiLU(), nn.Linear(width, width))
        self.inp = nn.Linear(x_dim, width)
        self.blocks = nn.ModuleList(FiLMBlock(width) for _ in range(blocks))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, x_dim))
        self.register_buffer("alpha_bar", alpha_bars(T), persistent=False)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        ct = c + self.time(time_features(t, self.T))
        h = self.inp(x_t)
        for b in self.blocks:
            h = b(h, ct)
        return self.out(h)

    def noised(self, x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_t, v) of q(x_t | x_0): x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps, the target v."""
        ab = self.alpha_bar[t][:, None]
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps, ab.sqrt() * eps - (1 - ab).sqrt() * x0

    @torch.no_grad()
    def ddim(self, c: torch.Tensor, mask: torch.Tensor, steps: int, generator: torch.Generator,
             eta: float = 0.0) -> torch.Tensor:
        """DDIM samples (B, x_dim) in the standardised space for conditions c (B, width); `mask`
        (B, x_dim) zeroes each hand's padding. steps: denoising steps from T-1 down to 0."""
        ts = torch.linspace(self.T - 1, 0, max(1, int(steps))).round().long().tolist()
        x = torch.randn(c.shape[0], self.x_dim, generator=generator, device=c.device) * mask
        for k, t in enumerate(ts):
            ab = self.alpha_bar[t]
            ab_prev = self.alpha_bar[ts[k + 1]] if k + 1 < len(ts) else torch.ones((), device=c.device)
            v = self(x, torch.full((c.shape[0],), t, device=c.device), c)
            x0 = (ab.sqrt() * x - (1 - ab).sqrt() * v).clamp(-X0_CLIP, X0_CLIP)
            eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()  # the noise consistent with the clipped x0
            sigma = eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
            z = torch.randn(x.shape, generator=generator, device=c.device)
            x = (ab_prev.sqrt() * x0 + (1 - ab_prev - sigma ** 2).clamp(min=0).sqrt() * eps + sigma * z) * mask
        return x


class Standardiser:
    """Per-hand affine map between the codec's vector and the network's unit-spread space."""

    def __init__(self, codec: GraspCodec, mean: list[list[float]], std: list[list[float]]):
        self.codec = codec
        self.mean = torch.tensor(mean, dtype=torch.float32)  # (n_hands, x_dim), 0 on padding
        self.std = torch.tensor(std, dtype=torch.float32)  # (n_hands, x_dim), 1 on padding
        self.masks = torch.tensor(np.stack([codec.mask(h) for h in codec.hands]))

    def forward(self, x: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        mean, std, mask = self.rows(hand, x.device)
        return (x - mean) / std * mask

    def inverse(self, z: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        mean, std, mask = self.rows(hand, z.device)
        return (z * std + mean) * mask

    def rows(self, hand: torch.Tensor, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean, std, mask) of each row's hand, on `device`."""
        h = hand.cpu()
        return self.mean[h].to(device), self.std[h].to(device), self.masks[h].to(device)


@register_agent("diffusion")
class DiffusionAgent(DecodedSamples, Agent):
    """Only from a checkpoint (written by agents.train_diffusion; make_agent("diffusion") loads the
    default). Options: ddim_steps (default: the value chosen on the val split at training time, in the
    checkpoint's config); eta (0: deterministic DDIM, the noise x_T alone makes the sample; 1: DDPM-like
    fresh noise at each step); samples (1): draw this many per observation and keep the best fit to
    the observed cloud (agents.fitting); backoff (false): back each sample off along its approach axis
    until it clears the cloud."""

    checkpoint_only = True  # make_agent("diffusion") loads the default checkpoint (agents.base.DEFAULT_CHECKPOINTS)

    def __init__(self, model: GraspDenoiser | None = None, config: dict | None = None, ddim_steps: int | None = None,
                 eta: float = 0.0, samples: int = 1, backoff: bool = False, seed: int = 0):
        if model is None or config is None:
            raise ValueError("diffusion agent is built from a checkpoint: --checkpoint DIR "
                             "(train one with python -m agents.train_diffusion --dataset DATA --out DIR)")
        self.model, self.config = model.eval(), dict(config)
        self.codec = GraspCodec(tuple(config["hands"]))
        self.hands = self.codec.hands
        self.std = Standardiser(self.codec, config["x_mean"], config["x_std"])
        self.ddim_steps = int(config["ddim_steps"] if ddim_steps is None else ddim_steps)
        if self.ddim_steps < 1:
            raise ValueError(f"diffusion: ddim_steps must be >= 1, got {ddim_steps}")
        if not 0.0 <= float(eta) <= 1.0:
            raise ValueError(f"diffusion: eta must be in [0, 1], got {eta}")
        if int(samples) < 1:
            raise ValueError(f"diffusion: samples must be >= 1, got {samples}")
        self.eta, self.samples, self.backoff = float(eta), int(samples), bool(backoff)
        self.seed(seed)

    def decode_batch(self, observations: list[dict]) -> list[Grasp]:
        """One raw DDIM sample per observation (repeat an observation for several), its noise drawn
        from the agent's rng: the batch's samples differ from each other and from the next call's."""
        hands, scales, pts, text, hand_ids = self.network_inputs(observations)
        generator = torch.Generator().manual_seed(int(self.rng.integers(2 ** 63)))
        with torch.no_grad():
            c = self.model.condition(pts, text, hand_ids, torch.as_tensor(np.log(scales), dtype=torch.float32))
            z = self.model.ddim(c, self.std.rows(hand_ids, c.device)[2], self.ddim_steps, generator, self.eta)
            x = self.std.inverse(z, hand_ids).numpy()
        return [Grasp.from_vector(h, self.codec.decode(h, xi, s)) for h, xi, s in zip(hands, x, scales)]

    # --- saving ----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), path / "model.pt")
        (path / "config.json").write_text(json.dumps(self.config, indent=1, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "DiffusionAgent":
        path = Path(path)
        for f in ("model.pt", "config.json"):
            if not (path / f).exists():
                raise FileNotFoundError(f"diffusion checkpoint {str(path)!r} has no {f} "
                                        "(write one with agents.train_diffusion)")
        config = json.loads((path / "config.json").read_text())
        model = build_model(config)
        model.load_state_dict(torch.load(path / "model.pt", map_location="cpu", weights_only=True))
        return cls(model, config, **kwargs)


def build_model(config: dict) -> GraspDenoiser:
    codec = GraspCodec(tuple(config["hands"]))
    return GraspDenoiser(len(codec.hands), codec.dim, T=config["T"], width=config["width"], blocks=config["blocks"],
                         point_width=config["point_width"], text_width=config["text_width"])
