"""Tri-plane encoding: three axis-aligned feature planes (xy, xz, yz), bilinear, summed.

The forward pass is `grid_sample` (bilinear, align_corners, border); its CPU backward
scatters into the plane one channel at a time and was ~15 % of a mapping iteration, so
`triplane_sample` has its own backward: the four corner weights of every point are
recomputed and the plane gradient is one accumulating `index_put_` of (4 N, C) rows per
plane (the same sums in another order), the point gradient analytic.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from mcnd.field import native

_AXES = ((0, 1), (0, 2), (1, 2))  # plane k spans axes (a, b): W along a, H along b


def _corners(xa: torch.Tensor, xb: torch.Tensor, H: int, W: int):
    """Bilinear corners of points (xa, xb) in [-1, 1] on an (H, W) plane, align_corners.

    xa, xb: (N,). Returns idx (4, N) int64 into the flattened plane (row-major, H x W),
    weights (4, N), frac (2, N) = (fx, fy) and inside (2, N) (not clipped to the border).
    Corners: (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1).
    """
    ix = (xa + 1) * (0.5 * (W - 1))
    iy = (xb + 1) * (0.5 * (H - 1))
    inside = torch.stack([(ix >= 0) & (ix <= W - 1), (iy >= 0) & (iy <= H - 1)])
    ix, iy = ix.clamp(0, W - 1), iy.clamp(0, H - 1)
    cx = ix.floor().clamp_(max=max(W - 2, 0))
    cy = iy.floor().clamp_(max=max(H - 2, 0))
    fx, fy = ix - cx, iy - cy
    i0 = cy.long() * W + cx.long()
    idx = torch.stack([i0, i0 + 1, i0 + W, i0 + W + 1])
    gx, gy = 1 - fx, 1 - fy
    w = torch.stack([gx * gy, fx * gy, gx * fy, fx * fy])
    return idx, w, torch.stack([fx, fy]), inside


class _TriPlaneSample(torch.autograd.Function):
    """Sum of the three planes' bilinear samples; own backward. The forward is grid_sample,
    or on the CPU in float32 the C kernel (native.c, the same corners and weights as
    _corners)."""

    @staticmethod
    def forward(ctx, x, xy, xz, yz):
        ctx.save_for_backward(x, xy, xz, yz)
        lib = native.usable(x, xy, xz, yz)
        if lib is not None:
            return native.triplane_forward(lib, x, [xy, xz, yz], _AXES)
        out = 0
        for plane, (a, b) in zip((xy, xz, yz), _AXES, strict=True):
            grid = x[:, (a, b)].view(1, 1, -1, 2).to(plane.dtype)
            s = Fn.grid_sample(
                plane, grid, mode="bilinear", padding_mode="border", align_corners=True
            )
            out = out + s[0, :, 0].t()
        return out

    @staticmethod
    def backward(ctx, g):
        x, *planes = ctx.saved_tensors
        g = g.contiguous()
        N, C = g.shape
        grads: list[torch.Tensor | None] = []
        grad_x = torch.zeros_like(x) if ctx.needs_input_grad[0] else None
        for k, (plane, (a, b)) in enumerate(zip(planes, _AXES, strict=True)):
            H, W = plane.shape[2], plane.shape[3]
            lib = native.usable(x, g) if ctx.needs_input_grad[1 + k] else None
            if lib is None or grad_x is not None:
                idx, w, frac, inside = _corners(x[:, a].to(g.dtype), x[:, b].to(g.dtype), H, W)
            if lib is not None:
                gp = native.plane_backward(lib, x, a, b, g, H, W)
                grads.append(gp.reshape(1, C, H, W).to(plane.dtype))
            elif ctx.needs_input_grad[1 + k]:
                rows = (w[:, :, None] * g[None]).reshape(4 * N, C)
                gp = torch.zeros(H * W, C, dtype=g.dtype, device=g.device)
                gp.index_put_((idx.reshape(-1),), rows, accumulate=True)
                grads.append(gp.t().reshape(1, C, H, W).to(plane.dtype))
            else:
                grads.append(None)
            if grad_x is not None:
                table = plane.detach()[0].reshape(C, H * W).t().contiguous().to(g.dtype)
                v = (table.index_select(0, idx.reshape(-1)).view(4, N, C) * g[None]).sum(-1)
                fx, fy = frac
                dfx = (1 - fy) * (v[1] - v[0]) + fy * (v[3] - v[2])
                dfy = (1 - fx) * (v[2] - v[0]) + fx * (v[3] - v[1])
                grad_x[:, a] += (dfx * inside[0] * (0.5 * (W - 1))).to(x.dtype)
                grad_x[:, b] += (dfy * inside[1] * (0.5 * (H - 1))).to(x.dtype)
        return (grad_x, *grads)


def triplane_sample(planes: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Sum of bilinear samples of the xy, xz and yz planes.

    planes: three (1, C, H, W) tensors, plane (a, b) has W along axis a and H
    along axis b; x: (N, 3) in [-1, 1]. Returns (N, C).
    """
    return _TriPlaneSample.apply(x, *planes)


class TriPlane(nn.Module):
    """Learnable tri-planes; `res` = grid vertices per axis (x, y, z).

    forward(x: (N, 3) in [-1, 1]) -> (N, channels). Init N(0, std^2) drawn from
    `generator` (None: torch's global RNG).
    """

    def __init__(
        self,
        res: tuple[int, int, int],
        channels: int,
        std: float = 0.01,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        rx, ry, rz = (max(2, int(r)) for r in res)
        shapes = [(ry, rx), (rz, rx), (rz, ry)]
        self.xy, self.xz, self.yz = (
            nn.Parameter(torch.randn(1, channels, h, w, generator=generator) * std)
            for h, w in shapes
        )
        self.out_dim = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return triplane_sample([self.xy, self.xz, self.yz], x)
