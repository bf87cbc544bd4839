"""Small MLP decoders: geometry -> (SDF in truncation units, feature z); colour -> RGB."""

from __future__ import annotations

import torch
from torch import nn


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two hidden layers of `hidden` units with ReLU, linear output."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out_dim),
    )


class GeometryDecoder(nn.Module):
    """(N, in_dim) -> sdf (N,) in [-1, 1] (tanh; units of the truncation), z (N, feature_dim)."""

    def __init__(self, in_dim: int, hidden: int, feature_dim: int):
        super().__init__()
        self.net = mlp(in_dim, hidden, 1 + feature_dim)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(h)
        return torch.tanh(out[:, 0]), out[:, 1:]


class ColorDecoder(nn.Module):
    """(N, in_dim) -> rgb (N, 3) in [0, 1] (sigmoid)."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(in_dim, hidden, 3)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(h))
