"""Tri-plane encoding: three axis-aligned feature planes (xy, xz, yz), bilinear, summed."""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn


def triplane_sample(planes: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Sum of bilinear samples of the xy, xz and yz planes.

    planes: three (1, C, H, W) tensors, plane (a, b) has W along axis a and H
    along axis b; x: (N, 3) in [-1, 1]. Returns (N, C).
    """
    out = 0
    for plane, (a, b) in zip(planes, ((0, 1), (0, 2), (1, 2)), strict=True):
        grid = x[:, (a, b)].view(1, 1, -1, 2).to(plane.dtype)
        s = Fn.grid_sample(plane, grid, mode="bilinear", padding_mode="border", align_corners=True)
        out = out + s[0, :, 0].t()
    return out


class TriPlane(nn.Module):
    """Learnable tri-planes; `res` = grid vertices per axis (x, y, z).

    forward(x: (N, 3) in [-1, 1]) -> (N, channels).
    """

    def __init__(self, res: tuple[int, int, int], channels: int, std: float = 0.01):
        super().__init__()
        rx, ry, rz = (max(2, int(r)) for r in res)
        shapes = [(ry, rx), (rz, rx), (rz, ry)]
        self.xy, self.xz, self.yz = (
            nn.Parameter(torch.randn(1, channels, h, w) * std) for h, w in shapes
        )
        self.out_dim = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return triplane_sample([self.xy, self.xz, self.yz], x)
