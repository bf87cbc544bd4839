"""SDF volume rendering: density sigma = sigmoid(-s / beta) / beta, termination weights."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """Per-ray results: rgb (R, 3), depth (R,), weights (R, S), acc (R,) = sum of weights."""

    rgb: torch.Tensor
    depth: torch.Tensor
    weights: torch.Tensor
    acc: torch.Tensor


def sdf_to_weights(sdf_m: torch.Tensor, t: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Termination weights along rays.

    sdf_m: (R, S) signed distance in metres (positive in front of surfaces);
    t: (R, S) ascending sample depths; beta: scalar (metres). Each sample
    owns the interval to the next one (the last repeats the previous
    spacing); alpha = 1 - exp(-sigma * dt); w_i = alpha_i prod_{j<i}(1 - alpha_j).
    The weights are non-negative and sum to at most 1.
    """
    sigma = torch.sigmoid(-sdf_m / beta) / beta
    dt = t[:, 1:] - t[:, :-1]
    dt = torch.cat([dt, dt[:, -1:]], -1).clamp(min=0)
    alpha = 1 - torch.exp(-sigma * dt)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha + 1e-10], -1), -1)
    return alpha * trans[:, :-1]


def composite(weights: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor) -> RenderOutput:
    """weights (R, S), rgb (R, S, 3), t (R, S) -> RenderOutput (depth = sum w t)."""
    return RenderOutput(
        rgb=(weights[..., None] * rgb).sum(1),
        depth=(weights * t).sum(1),
        weights=weights,
        acc=weights.sum(1),
    )
