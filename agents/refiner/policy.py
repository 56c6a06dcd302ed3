"""The refiner network: features of a proposed grasp -> a Gaussian over a residual, and a value.

A small PointNet over the hand-centred object points, joined with the state vector
(features.refiner_features), then a shared MLP with one residual head per hand and a value head.
The residual is `tanh(u)` of a Gaussian sample u, so it is bounded by construction; PPO's ratio
uses the log-density of u (the tanh Jacobian cancels in the ratio). The residual heads start at
zero: an untrained refiner returns its base agent's grasp.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .features import ACTION_DIM, REFINER_HANDS, STATE_DIM, residual_bounds

POINT_WIDTH = 128  # PointNet feature: enough for the local surface under a hand (~256 points)
WIDTH = 256  # MLP width: ~0.15 M parameters, trains at thousands of samples per second on one core
# Exploration std of u at the start: 0.1 of the bound (3 mm, 1.4 deg, 2 % of a joint's range). Grasps
# are fragile: at 0.3 (9 mm, 4 deg) the sampled residuals broke nearly every proposal that held (train
# success of retrieval's proposals fell from ~15 % to ~1 %) and PPO had no successes to learn from.
INIT_STD = 0.1


class ProposalNet(nn.Module):
    """features.refiner_features -> a WIDTH vector: max-pooled PointNet of the local points + the state."""

    def __init__(self):
        super().__init__()
        self.point_net = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, POINT_WIDTH), nn.ReLU(),
                                       nn.Linear(POINT_WIDTH, POINT_WIDTH))
        self.trunk = nn.Sequential(nn.Linear(POINT_WIDTH + STATE_DIM, WIDTH), nn.ReLU(),
                                   nn.Linear(WIDTH, WIDTH), nn.ReLU())

    def forward(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([self.point_net(points).max(dim=1).values, state], dim=1))


class RefinerPolicy(ProposalNet):
    def __init__(self, init_std: float = INIT_STD):
        super().__init__()
        self.mean = nn.Linear(WIDTH, len(REFINER_HANDS) * ACTION_DIM)  # one block per hand
        nn.init.zeros_(self.mean.weight)  # the untrained refiner is the identity (its gradient is not zero)
        nn.init.zeros_(self.mean.bias)
        self.log_std = nn.Parameter(torch.full((len(REFINER_HANDS), ACTION_DIM), math.log(init_std)))
        self.value = nn.Linear(WIDTH, 1)
        self.bounds = residual_bounds()  # the residual's scale per hand (load_refiner: the checkpoint's)

    def forward(self, points: torch.Tensor, state: torch.Tensor):
        """(mean of u, log std of u, value) for a batch; hand = argmax of the state's one-hot."""
        z = ProposalNet.forward(self, points, state)
        hand = state[:, : len(REFINER_HANDS)].argmax(dim=1)
        mean = self.mean(z).view(-1, len(REFINER_HANDS), ACTION_DIM)[torch.arange(len(z)), hand]
        return mean, self.log_std[hand].expand_as(mean), self.value(z).squeeze(1)

    def distribution(self, points, state):
        mean, log_std, value = self(points, state)
        return torch.distributions.Normal(mean, log_std.exp()), value

    @torch.no_grad()
    def residual(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The deterministic residual (tanh of the mean) in [-1, 1]: what the refined agent applies."""
        mean, _, _ = self(points, state)
        return torch.tanh(mean)
