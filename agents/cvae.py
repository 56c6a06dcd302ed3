"""`cvae`: a conditional VAE grasp generator in the spirit of GraspTTA (Jiang et al. 2021).

condition c = MLP([PointNet(object points / scale), MLP(MiniLM(instruction)), one-hot(hand), log scale])
encoder   q(z | x, c): MLP([x, c]) -> mean, log-variance of z          (training only)
decoder   p(x | z, c): MLP([z, c]) -> x                                   (z ~ N(0, z_scale^2 I) at test)

x is one network vector for every hand (`GraspCodec`): wrist position / scale (3), the first two
columns of the wrist rotation (6: continuous, unlike axis-angle), joints mapped to [-1, 1] by their
limits and zero-padded to the longest hand (a mask marks the real ones). Training loss (see
agents.train_cvae): masked MSE on x + hand-point distance after forward kinematics + beta KL.
GraspTTA's test-time adaptation (contact-consistency refinement) is not done here.

Train with `python -m agents.train_cvae --dataset DIR --out CKPT`; use with `--agent cvae
--checkpoint CKPT`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from .base import Agent, register_agent
from .common import TEXT_DIM, DecodedSamples, subsample  # noqa: F401 (subsample: train_cvae's too)


class GraspCodec:
    """Grasp vector <-> the network's fixed-length vector, for a tuple of hands."""

    def __init__(self, hands: tuple[str, ...]):
        self.hands = tuple(hands)
        self.specs = [get_hand(h) for h in self.hands]
        self.max_joints = max(s.n_joints for s in self.specs)
        self.dim = 9 + self.max_joints

    def hand_index(self, hand: str) -> int:
        return self.hands.index(hand)

    def mask(self, hand: str) -> np.ndarray:
        m = np.zeros(self.dim, np.float32)
        m[: 9 + get_hand(hand).n_joints] = 1.0
        return m

    def encode(self, hand: str, v: np.ndarray, scale: float) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        spec = get_hand(hand)
        v = np.asarray(v, np.float64)
        lim = spec.joint_limits
        x = np.zeros(self.dim, np.float32)
        x[:3] = v[:3] / scale
        x[3:9] = Rotation.from_rotvec(v[3:6]).as_matrix()[:, :2].T.reshape(-1)
        x[9:9 + spec.n_joints] = 2 * (v[6:] - lim[:, 0]) / (lim[:, 1] - lim[:, 0]) - 1
        return x

    @staticmethod
    def rotation(x6: torch.Tensor) -> torch.Tensor:
        """(B, 6) -> (B, 3, 3) by Gram-Schmidt (Zhou et al. 2019)."""
        a, b = x6[:, :3], x6[:, 3:6]
        c1 = a / a.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        b = b - (c1 * b).sum(-1, keepdim=True) * c1
        c2 = b / b.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return torch.stack([c1, c2, torch.cross(c1, c2, dim=-1)], dim=-1)

    def joints(self, hand: str, x: torch.Tensor) -> torch.Tensor:
        spec = get_hand(hand)
        lim = torch.as_tensor(spec.joint_limits, dtype=x.dtype)
        u = x[:, 9:9 + spec.n_joints].clamp(-1, 1)
        return lim[:, 0] + (u + 1) / 2 * (lim[:, 1] - lim[:, 0])

    def decode(self, hand: str, x: np.ndarray, scale: float) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        xt = torch.as_tensor(np.asarray(x, np.float32))[None]
        R = self.rotation(xt[:, 3:9])[0].double().numpy()
        q = self.joints(hand, xt)[0].double().numpy()
        return np.concatenate([np.asarray(x[:3], np.float64) * scale, Rotation.from_matrix(R).as_rotvec(), q])


class PointNet(nn.Module):
    """Shared per-point MLP + max pool (Qi et al. 2017), without the input transform nets."""

    def __init__(self, width: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, width))

    def forward(self, pts: torch.Tensor) -> torch.Tensor:  # (B, N, 3) -> (B, width)
        return self.mlp(pts).max(dim=1).values


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class GraspCVAE(nn.Module):
    def __init__(self, n_hands: int, x_dim: int, latent: int = 32, width: int = 256, point_width: int = 256,
                 text_width: int = 128):
        super().__init__()
        self.latent, self.n_hands = latent, n_hands
        self.points = PointNet(point_width)
        self.text = mlp([TEXT_DIM, text_width])
        c_in = point_width + text_width + n_hands + 1
        self.cond = nn.Sequential(mlp([c_in, width, width]), nn.ReLU())
        self.enc = mlp([x_dim + width, width, width, 2 * latent])
        self.dec = mlp([latent + width, width, width, x_dim])

    def condition(self, pts: torch.Tensor, text: torch.Tensor, hand: torch.Tensor, log_scale: torch.Tensor,
                  index: torch.Tensor | None = None) -> torch.Tensor:
        """pts (U, N, 3) normalised clouds; `index` maps each sample to its cloud (default: one each),
        so that a batch runs the PointNet once per distinct object. hand: (B,) hand indices."""
        feat = self.points(pts)
        feat = feat if index is None else feat[index]
        onehot = nn.functional.one_hot(hand, self.n_hands).to(feat.dtype)
        return self.cond(torch.cat([feat, self.text(text), onehot, log_scale[:, None]], -1))

    def forward(self, x: torch.Tensor, c: torch.Tensor):
        mu, logvar = self.enc(torch.cat([x, c], -1)).chunk(2, dim=-1)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        return self.dec(torch.cat([z, c], -1)), mu, logvar

    def sample(self, c: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.dec(torch.cat([z, c], -1))


@register_agent("cvae")
class CVAEAgent(DecodedSamples, Agent):
    """Only from a checkpoint (`--checkpoint`, written by agents.train_cvae). Options: z_scale
    (default: the value chosen on the val split at training time, in the checkpoint's config);
    samples (1): decode this many z per observation and keep the best fit to the observed cloud
    (agents.fitting, a cheap stand-in for GraspTTA's test-time adaptation); backoff (false): back
    each decoded hand off along its approach axis until it clears the cloud."""

    checkpoint_only = True  # make_agent("cvae") loads the default checkpoint (agents.base.DEFAULT_CHECKPOINTS)

    def __init__(self, model: GraspCVAE | None = None, config: dict | None = None, z_scale: float | None = None,
                 samples: int = 1, backoff: bool = False, seed: int = 0):
        if model is None or config is None:
            raise ValueError("cvae agent is built from a checkpoint: --checkpoint DIR "
                             "(train one with python -m agents.train_cvae --dataset DATA --out DIR)")
        self.model, self.config = model.eval(), dict(config)
        self.codec = GraspCodec(tuple(config["hands"]))
        self.hands = self.codec.hands
        self.z_scale = float(config.get("z_scale", 1.0) if z_scale is None else z_scale)
        if int(samples) < 1:
            raise ValueError(f"cvae: samples must be >= 1, got {samples}")
        self.samples, self.backoff = int(samples), bool(backoff)
        self.seed(seed)

    def decode_batch(self, observations: list[dict]) -> list[Grasp]:
        """One decoded grasp per observation, z ~ N(0, z_scale^2 I) from the agent's rng."""
        hands, scales, pts, text, hand_ids = self.network_inputs(observations)
        z = self.rng.normal(size=(len(observations), self.model.latent)) * self.z_scale
        with torch.no_grad():
            c = self.model.condition(pts, text, hand_ids, torch.as_tensor(np.log(scales), dtype=torch.float32))
            x = self.model.sample(c, torch.as_tensor(z, dtype=torch.float32)).numpy()
        return [Grasp.from_vector(h, self.codec.decode(h, xi, s)) for h, xi, s in zip(hands, x, scales)]

    # --- saving ----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), path / "model.pt")
        (path / "config.json").write_text(json.dumps({**self.config, "z_scale": self.z_scale}, indent=1,
                                                     sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "CVAEAgent":
        path = Path(path)
        for f in ("model.pt", "config.json"):
            if not (path / f).exists():
                raise FileNotFoundError(f"cvae checkpoint {str(path)!r} has no {f} (write one with agents.train_cvae)")
        config = json.loads((path / "config.json").read_text())
        model = build_model(config)
        model.load_state_dict(torch.load(path / "model.pt", map_location="cpu", weights_only=True))
        return cls(model, config, **kwargs)


def build_model(config: dict) -> GraspCVAE:
    codec = GraspCodec(tuple(config["hands"]))
    return GraspCVAE(len(codec.hands), codec.dim, latent=config["latent"], width=config["width"],
                     point_width=config["point_width"], text_width=config["text_width"])
