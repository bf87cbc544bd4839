"""Keyframe covisibility from mean rigid flow, and edge selection.

The rigid flow of pair (i, j) is the mean pixel displacement of keyframe i's
grid points back-projected with their current inverse depth and projected
into keyframe j with the current poses; pairs whose points mostly leave j's
image are not covisible.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mcnd.geometry import se3
from mcnd.tracking.dba import Camera


@dataclass
class Covisibility:
    """mean_flow: (P,) px (inf where not covisible); inview: (P,) fraction of i's points in j."""

    mean_flow: torch.Tensor
    inview: torch.Tensor


def rigid_flow(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    grid: torch.Tensor,
    cam: Camera,
    ii: torch.Tensor,
    jj: torch.Tensor,
    width: int,
    height: int,
    min_inview: float = 0.5,
) -> Covisibility:
    """Mean rigid flow of pairs (ii, jj). G: (N, 4, 4) w2c; z: (N, M); rays, grid: (M, 3), (M, 2)."""
    Gji = G[jj] @ se3.inv(G[ii])
    X = rays[None] / z[ii][..., None]
    Xj = X @ Gji[:, :3, :3].transpose(-1, -2) + Gji[:, None, :3, 3]
    Z = Xj[..., 2]
    ok = Z > 0.05
    Zs = torch.where(ok, Z, torch.ones_like(Z))
    u = cam.fx * Xj[..., 0] / Zs + cam.cx
    v = cam.fy * Xj[..., 1] / Zs + cam.cy
    ok = ok & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    d = torch.stack([u, v], -1) - grid[None]
    n = ok.sum(1).clamp(min=1)
    mean = (d.norm(dim=-1) * ok).sum(1) / n
    inview = ok.float().mean(1)
    mean = torch.where(inview >= min_inview, mean, torch.full_like(mean, float("inf")))
    return Covisibility(mean, inview)


def suppress_neighbours(candidates: list[tuple[float, int]], radius: int, limit: int) -> list[int]:
    """Pick at most `limit` keyframes from (score, id), best (lowest) first, none
    within `radius` ids of an already picked one (neighbour suppression)."""
    picked: list[int] = []
    for _, k in sorted(candidates):
        if len(picked) >= limit:
            break
        if all(abs(k - p) > radius for p in picked):
            picked.append(k)
    return picked
