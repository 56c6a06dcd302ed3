"""The refiner network: features of a proposed grasp -> a Gaussian over a residual, and a value.

A small PointNet over the hand-centred object points, joined with the state vector
(features.refiner_features), then a shared MLP with one residual head per hand and a value head.
The residual is `tanh(u)` of a Gaussian sample u, so it is bounded by construction; PPO's ratio
uses the log-density of u (the tanh Jacobian cancels in the ratio). Heads start near zero: an
untrained refiner returns its base agent's grasp.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from mg_env.hands import get_hand

from .features import MAX_DIM, REFINER_HANDS, STATE_DIM

POINT_WIDTH = 128  # PointNet feature: enough for the local surface under a hand (~256 points)
WIDTH = 256  # MLP width: ~0.15 M parameters, trains at thousands of samples per second on one core
INIT_STD = 0.3  # exploration std of u at the start: tanh(0.3) ~ 0.3 of the bound (~1 cm, ~4 deg)
HEAD_INIT = 0.01  # small initial residual heads: the refiner starts as the identity


class RefinerPolicy(nn.Module):
    def __init__(self):
        super().__init__()
        self.dims = [get_hand(h).grasp_dim for h in REFINER_HANDS]  # per hand index of the features
        self.point_net = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, POINT_WIDTH), nn.ReLU(),
                                       nn.Linear(POINT_WIDTH, POINT_WIDTH))
        self.trunk = nn.Sequential(nn.Linear(POINT_WIDTH + STATE_DIM, WIDTH), nn.ReLU(),
                                   nn.Linear(WIDTH, WIDTH), nn.ReLU())
        self.mean = nn.Linear(WIDTH, len(REFINER_HANDS) * MAX_DIM)  # one MAX_DIM block per hand
        nn.init.normal_(self.mean.weight, std=HEAD_INIT)
        nn.init.zeros_(self.mean.bias)
        self.log_std = nn.Parameter(torch.full((len(REFINER_HANDS), MAX_DIM), math.log(INIT_STD)))
        self.value = nn.Linear(WIDTH, 1)

    def forward(self, points: torch.Tensor, state: torch.Tensor):
        """(mean of u, log std of u, value) for a batch; hand = argmax of the state's one-hot."""
        h = self.point_net(points).max(dim=1).values
        z = self.trunk(torch.cat([h, state], dim=1))
        hand = state[:, : len(REFINER_HANDS)].argmax(dim=1)
        mean = self.mean(z).view(-1, len(REFINER_HANDS), MAX_DIM)[torch.arange(len(z)), hand]
        return mean, self.log_std[hand].expand_as(mean), self.value(z).squeeze(1)

    def mask(self, state: torch.Tensor) -> torch.Tensor:
        """(batch, MAX_DIM) 1 for the dims of each row's hand, 0 for padding."""
        hand = state[:, : len(REFINER_HANDS)].argmax(dim=1)
        dims = torch.tensor(self.dims, device=state.device)[hand]
        return (torch.arange(MAX_DIM, device=state.device)[None] < dims[:, None]).float()

    def distribution(self, points, state):
        mean, log_std, value = self(points, state)
        return torch.distributions.Normal(mean, log_std.exp()), value

    @torch.no_grad()
    def residual(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The deterministic residual (tanh of the mean) in [-1, 1]: what the refined agent applies."""
        mean, _, _ = self(points, state)
        return torch.tanh(mean) * self.mask(state)
