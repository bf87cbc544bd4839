"""Multi-resolution hash grid encoding (instant-NGP style), naive and fast.

Both implementations share the same parameterisation: L levels, resolutions
from `base_res` to `finest_res` in a geometric progression, T = 2**log2_size
entries per level, F features, trilinear interpolation over the 8 cell
corners. Levels whose dense grid fits T entries are indexed densely, the
others through the spatial hash (x * 1) ^ (y * 2654435761) ^ (z * 805459861).

Inputs are points in [-1, 1]^3 (the submap's normalised box); outputs are
(N, L * F) features, level-major.

`hash_encode_naive` is the pure-torch reference (autograd through gathers);
`hash_encode` is a custom autograd Function that computes all levels in one
pass over a fused (L * T, F) table and accumulates the table gradient with a
single `index_add_` (no autograd graph of gathers), and also gives the point
gradient analytically (needed for pose refinement). On the CPU in float32, where the
points need no gradient, `hash_encode` runs the C kernels of native.c instead.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from mcnd.field import native

_PRIMES = (1, 2654435761, 805459861)
# corner offsets (8, 3): bit d of corner c selects the upper vertex on axis d
_CORNERS = torch.tensor([[(c >> d) & 1 for d in range(3)] for c in range(8)], dtype=torch.int64)


def level_resolutions(levels: int, base_res: int, finest_res: int) -> list[int]:
    """Grid resolutions per level: floor(base * b**l), b = (finest/base)**(1/(L-1))."""
    if levels == 1:
        return [int(finest_res)]
    b = math.exp((math.log(finest_res) - math.log(base_res)) / (levels - 1))
    return [int(math.floor(base_res * b**l)) for l in range(levels)]


def hash_encode_naive(
    x: torch.Tensor, table: torch.Tensor, res: torch.Tensor, dense: torch.Tensor
) -> torch.Tensor:
    """Reference: per level, gather 8 corners and blend, autograd through indexing.

    x: (N, 3) in [-1, 1]; table: (L, T, F); res: (L,) int64; dense: (L,) bool.
    Returns (N, L * F).
    """
    L, T, F = table.shape
    u = ((x + 1) * 0.5).clamp(0.0, 1.0)
    out = []
    for l in range(L):
        r = int(res[l])
        pos = u * r
        cell = pos.detach().floor().clamp(max=r - 1)
        frac = pos - cell
        cell = cell.long()
        feat = torch.zeros(x.shape[0], F, dtype=table.dtype, device=x.device)
        for c in range(8):
            off = _CORNERS[c].to(x.device)
            v = cell + off
            if bool(dense[l]):
                idx = v[:, 0] + (r + 1) * (v[:, 1] + (r + 1) * v[:, 2])
            else:
                idx = ((v[:, 0] * _PRIMES[0]) ^ (v[:, 1] * _PRIMES[1]) ^ (v[:, 2] * _PRIMES[2])) & (
                    T - 1
                )
            w = torch.ones(x.shape[0], dtype=x.dtype, device=x.device)
            for d in range(3):
                w = w * (frac[:, d] if off[d] else 1 - frac[:, d])
            feat = feat + w[:, None] * table[l][idx]
        out.append(feat)
    return torch.cat(out, dim=-1)


def _fused_index_weights(x: torch.Tensor, res: torch.Tensor, size: int, dense: torch.Tensor):
    """Indices into the fused (L * T) table and trilinear weights of all corners.

    x: (N, 3) in [-1, 1]; res: (L,) int64; dense: (L,) bool (dense levels first).
    Returns idx (L, 8, N) int32, w (L, 8, N), frac (L, 3, N), scale (L,) = d pos / d x.
    Corner c = bx + 2 by + 4 bz. Points are the innermost (contiguous) axis so
    every elementwise op runs long vector loops; the index is built per axis
    and combined by broadcasting; int32 arithmetic wraps like the uint32 hash
    of instant-NGP, so the low log2(T) bits equal the int64 reference.
    """
    L = res.shape[0]
    N = x.shape[0]
    u = ((x.t() + 1) * 0.5).clamp(0.0, 1.0)  # (3, N)
    scale = res.to(x.dtype)
    pos = u[None] * scale[:, None, None]  # (L, 3, N)
    cellf = torch.minimum(pos.floor(), (res - 1).to(x.dtype)[:, None, None])
    frac = pos - cellf
    cell = cellf.int()  # (L, 3, N)
    n_dense = int(dense.sum())
    offset = (torch.arange(L, device=x.device, dtype=torch.int32) * size)[:, None]
    # per-axis terms of the lower (0) and upper (1) vertex, (L, N) each, contiguous
    terms = []
    r1 = (res + 1).int()[:, None]
    stride = torch.ones(L, 1, dtype=torch.int32, device=x.device)
    primes = torch.tensor(_PRIMES, dtype=torch.int64).to(torch.int32)  # wrapped like uint32
    for d in range(3):
        c0 = cell[:, d]
        lo = torch.empty_like(c0)
        hi = torch.empty_like(c0)
        if n_dense:
            torch.mul(c0[:n_dense], stride[:n_dense], out=lo[:n_dense])
            torch.add(lo[:n_dense], stride[:n_dense], out=hi[:n_dense])
        if n_dense < L:
            torch.mul(c0[n_dense:], primes[d], out=lo[n_dense:])
            torch.add(lo[n_dense:], primes[d], out=hi[n_dense:])
        terms.append((lo, hi))
        stride = stride * r1
    idx = torch.empty(L, 8, N, dtype=torch.int32, device=x.device)
    w = torch.empty(L, 8, N, dtype=x.dtype, device=x.device)
    wa = [(1 - frac[:, d], frac[:, d]) for d in range(3)]
    mask = size - 1
    for c in range(8):
        bx, by, bz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        tx, ty, tz = terms[0][bx], terms[1][by], terms[2][bz]
        o = idx[:, c]
        if n_dense:
            od = o[:n_dense]
            torch.add(tx[:n_dense], ty[:n_dense], out=od)
            od.add_(tz[:n_dense])
        if n_dense < L:
            oh = o[n_dense:]
            torch.bitwise_xor(tx[n_dense:], ty[n_dense:], out=oh)
            oh.bitwise_xor_(tz[n_dense:]).bitwise_and_(mask)
        o.add_(offset)
        torch.mul(wa[0][bx], wa[1][by], out=w[:, c])
        w[:, c].mul_(wa[2][bz])
    return idx, w, frac, scale * 0.5


def _trilinear_grad_lcn(frac: torch.Tensor) -> torch.Tensor:
    """frac (L, 3, N) -> d w / d frac as (L, 3, 8, N), corner c = bx + 2 by + 4 bz."""
    wa = torch.stack([1 - frac, frac], dim=2)  # (L, 3, 2, N)
    da = torch.stack([-torch.ones_like(frac), torch.ones_like(frac)], dim=2)
    L, _, _, N = wa.shape
    gx = wa[:, 2, :, None, None] * wa[:, 1, None, :, None] * da[:, 0, None, None, :]
    gy = wa[:, 2, :, None, None] * da[:, 1, None, :, None] * wa[:, 0, None, None, :]
    gz = da[:, 2, :, None, None] * wa[:, 1, None, :, None] * wa[:, 0, None, None, :]
    return torch.stack([gx.reshape(L, 8, N), gy.reshape(L, 8, N), gz.reshape(L, 8, N)], 1)


class _NativeHashEncode(torch.autograd.Function):
    """hash_encode by the C kernels (native.c): the table gradient only (points without
    a gradient: `hash_encode` takes _HashEncode where a point gradient is needed)."""

    @staticmethod
    def forward(ctx, x, table, res, dense, lib):
        ctx.save_for_backward(x, res, dense)
        ctx.lib, ctx.shape = lib, tuple(table.shape)
        return native.hash_forward(lib, x, table, res, dense)

    @staticmethod
    def backward(ctx, grad_out):
        x, res, dense = ctx.saved_tensors
        grad_table = None
        if ctx.needs_input_grad[1]:
            grad_table = native.hash_backward(ctx.lib, x, grad_out, ctx.shape, res, dense)
        return None, grad_table, None, None, None


class _HashEncode(torch.autograd.Function):
    """Fused all-level hash encoding with analytic backward (table and points)."""

    @staticmethod
    def forward(ctx, x, table, res, dense):
        L, T, F = table.shape
        N = x.shape[0]
        idx, w, frac, scale = _fused_index_weights(x, res, T, dense)
        flat_idx = idx.reshape(-1)
        table_f = table.detach().permute(2, 0, 1).reshape(F, L * T)  # feature-major copy
        out = torch.zeros(L, F, N, dtype=x.dtype, device=x.device)
        for f in range(F):
            vals = table_f[f].index_select(0, flat_idx).view(L, 8, N)
            acc = out[:, f]
            for c in range(8):  # accumulate in place: no (L, 8, N) product is formed
                acc.addcmul_(vals[:, c], w[:, c])
        ctx.save_for_backward(flat_idx, w, frac, scale, x)
        ctx.table_f = table_f if ctx.needs_input_grad[0] else None
        ctx.shape = (L, T, F)
        ctx.table_meta = (table.dtype, table.device)
        return out.permute(2, 0, 1).reshape(N, L * F)

    @staticmethod
    def backward(ctx, grad_out):
        flat_idx, w, frac, scale, x = ctx.saved_tensors
        L, T, F = ctx.shape
        dtype, device = ctx.table_meta
        N = grad_out.shape[0]
        g = grad_out.reshape(N, L, F).permute(2, 1, 0).contiguous()  # (F, L, N)
        grad_table = grad_x = None
        if ctx.needs_input_grad[1]:
            cols = []
            for f in range(F):
                contrib = (w * g[f][:, None, :]).view(-1)
                if device.type == "cpu":
                    cols.append(torch.bincount(flat_idx, weights=contrib, minlength=L * T))
                else:
                    acc = torch.zeros(L * T, dtype=dtype, device=device)
                    cols.append(acc.index_add_(0, flat_idx.long(), contrib))
            grad_table = torch.stack(cols, dim=-1).to(dtype).view(L, T, F)
        if ctx.needs_input_grad[0]:
            table_f = ctx.table_f
            gv = sum(
                table_f[f].index_select(0, flat_idx).view(L, 8, N) * g[f][:, None, :]
                for f in range(F)
            )  # (L, 8, N)
            dw = _trilinear_grad_lcn(frac)  # (L, 3, 8, N)
            dfrac = (dw * gv[:, None]).sum(2)  # (L, 3, N)
            grad_x = (dfrac * scale[:, None, None]).sum(0).t()
            inside = (x > -1) & (x < 1)
            grad_x = grad_x * inside
        return grad_x, grad_table, None, None


def hash_encode(
    x: torch.Tensor, table: torch.Tensor, res: torch.Tensor, dense: torch.Tensor
) -> torch.Tensor:
    """Fast fused hash encoding; same values and gradients as `hash_encode_naive`.

    x: (N, 3) in [-1, 1]; table: (L, T, F); res: (L,) int64; dense: (L,) bool.
    Returns (N, L * F).
    """
    lib = None if x.requires_grad else native.usable(x, table)
    if lib is not None:
        return _NativeHashEncode.apply(x, table, res, dense, lib)
    return _HashEncode.apply(x, table, res, dense)


class HashGrid(nn.Module):
    """Learnable hash grid: table (L, T, F), init U(-1e-4, 1e-4) drawn from `generator`
    (None: torch's global RNG).

    forward(x: (N, 3) in [-1, 1]) -> (N, L * F).
    """

    def __init__(
        self,
        levels: int,
        log2_size: int,
        features: int,
        base_res: int,
        finest_res: int,
        naive: bool = False,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        T = 2**log2_size
        res = level_resolutions(levels, base_res, max(finest_res, base_res))
        self.register_buffer("res", torch.tensor(res, dtype=torch.int64), persistent=False)
        self.register_buffer(
            "dense",
            torch.tensor([(r + 1) ** 3 <= T for r in res], dtype=torch.bool),
            persistent=False,
        )
        self.table = nn.Parameter(
            torch.empty(levels, T, features).uniform_(-1e-4, 1e-4, generator=generator)
        )
        self.naive = naive
        self.out_dim = levels * features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fn = hash_encode_naive if self.naive else hash_encode
        return fn(x, self.table, self.res, self.dense)
