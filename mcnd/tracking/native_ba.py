"""The dense BA's per-point kernels in C (native_ba.c), loaded with ctypes.

Built and cached as the field's kernels are (`mcnd.field.native.build`: the system's C
compiler on first use, the shared object under $MCND_CACHE). Without a compiler, with
MCND_NATIVE=0, or for tensors that are not CPU float64, `usable` is None and dba.py runs
its torch code (the same values up to float rounding; tests/unit/test_dba.py compares
both). Each function returns per-edge sums: H (E, 6, 6) = sum w J^T J and g (E, 6) = sum
w J^T r of the prediction's Jacobian J with respect to pose j, and the cost (E,).
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import torch

from mcnd.field import native

_SOURCE = Path(__file__).with_name("native_ba.c")
_P, _I, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
_SIGNATURES = {
    "mcnd_ba_flow": [_P, _I, _I, _P, _P, _P, _P, _P, _D, _I, _P, _P, _P, _P, _P, _P],
    "mcnd_ba_photo": [_P, _I, _I, _P, _P, _P, _P, _P, _I, _P, _I, _I, _P, _D, _D, _P, _P, _P],
    "mcnd_ba_geo": [
        *[_P, _I, _I, _P, _P, _P, _P, _I, _P, _I, _I, _P],
        *[_D, _D, _D, _D, _P, _P, _P, _P, _P],
    ],
    "mcnd_ba_schur": [_P, _P, _I, _I, _P, _P, _I, _P],
}


@functools.lru_cache(maxsize=1)
def kernels() -> ctypes.CDLL | None:
    """The loaded kernels, or None (MCND_NATIVE=0, no compiler, a failed build: logged once)."""
    return native.load(_SOURCE, _SIGNATURES, "BA")


def usable(*tensors: torch.Tensor) -> ctypes.CDLL | None:
    """The kernels when every tensor is a CPU float64 tensor, else None."""
    if any(t.device.type != "cpu" or t.dtype != torch.float64 for t in tensors):
        return None
    return kernels()


def _c(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.to(dtype).contiguous()


def _cam(cam) -> torch.Tensor:
    return torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)


def _sums(E: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    d = torch.float64
    return torch.empty(E, 6, 6, dtype=d), torch.empty(E, 6, dtype=d), torch.empty(E, dtype=d)


def _frames(images, height: int, width: int, jj: torch.Tensor):
    """(addresses (N,) int64 of each frame's first plane, the planes' stride in floats, the
    tensors to keep alive) of stacked (C, N * H * W) float32 planes or a list of N (C, H * W)
    ones; jj (E,) must name frames among them."""
    hw = int(height) * int(width)
    if isinstance(images, torch.Tensor):
        img = _c(images, torch.float32)
        n = img.shape[1] // hw
        ptrs = img.data_ptr() + 4 * hw * torch.arange(n, dtype=torch.int64)
        keep, cs = [img], img.shape[1]
    else:
        keep = [_c(t, torch.float32) for t in images]
        if any(t.shape[-1] != hw for t in keep):
            raise ValueError(f"frame planes of {hw} pixels expected")
        ptrs = torch.tensor([t.data_ptr() for t in keep], dtype=torch.int64)
        n, cs = len(keep), hw
    if len(jj) and not (0 <= int(jj.min()) and int(jj.max()) < n):
        raise IndexError(f"edge target frame out of the {n} frames")
    return ptrs, cs, keep


def flow(lib, Gji, zi, rays, target, weight, cam, huber_px: float, with_depth: bool):
    """Flow edges: Gji (E, 4, 4); zi (E, M) source inverse depths; rays (M, 3); target
    (E, M, 2); weight (E, M). Returns H, g, cost and, with_depth, Cz (E, M) = w |Jz|^2,
    wz (E, M) = w Jz . r and Ej (E, M, 6) = Jj^T w Jz (else None)."""
    E, M = zi.shape
    Gji, zi, rays = _c(Gji, torch.float64), _c(zi, torch.float64), _c(rays, torch.float64)
    target, weight = _c(target, torch.float64), _c(weight, torch.float64)
    H, g, cost = _sums(E)
    d = torch.float64
    Cz = torch.empty(E, M, dtype=d) if with_depth else torch.empty(0, dtype=d)
    wz = torch.empty(E, M, dtype=d) if with_depth else torch.empty(0, dtype=d)
    Ej = torch.empty(E, M, 6, dtype=d) if with_depth else torch.empty(0, dtype=d)
    c = _cam(cam)
    p = lambda t: t.data_ptr()  # noqa: E731
    lib.mcnd_ba_flow(
        p(Gji), E, M, p(zi), p(rays), p(target), p(weight), p(c), float(huber_px),
        int(with_depth), p(H), p(g), p(cost), p(Cz), p(wz), p(Ej),
    )  # fmt: skip
    if not with_depth:
        return H, g, cost, None, None, None
    return H, g, cost, Cz, wz, Ej


def photo(lib, Gji, z, rays, ref, valid, images, jj, height: int, width: int, cam, weight, huber):
    """Photometric edges: z, ref, valid (E, P) of each edge's source points; images
    (3, N * H * W) float32 planes or a list of N frames' (3, H * W); jj (E,). Returns H, g,
    cost."""
    E, P = z.shape
    Gji, z, rays = _c(Gji, torch.float64), _c(z, torch.float64), _c(rays, torch.float64)
    ref, valid = _c(ref, torch.float64), _c(valid, torch.uint8)
    jj = _c(jj, torch.int64)
    ptrs, cs, _keep = _frames(images, height, width, jj)
    H, g, cost = _sums(E)
    c = _cam(cam)
    p = lambda t: t.data_ptr()  # noqa: E731
    lib.mcnd_ba_photo(
        p(Gji), E, P, p(z), p(rays), p(ref), p(valid), p(ptrs), cs, p(jj),
        int(height), int(width), p(c), float(weight), float(huber), p(H), p(g), p(cost),
    )  # fmt: skip
    return H, g, cost


def geo(lib, Gji, z, rays, valid, depth, jj, height: int, width: int, cam, term):
    """Depth edges (a dba.GeoTerm's settings in term): z, valid (E, P); depth (3, N * H * W)
    float32 planes or a list of N frames' (3, H * W); jj (E,). Returns H, g, cost and the
    used residuals' magnitudes (K,)."""
    E, P = z.shape
    Gji, z, rays = _c(Gji, torch.float64), _c(z, torch.float64), _c(rays, torch.float64)
    valid, jj = _c(valid, torch.uint8), _c(jj, torch.int64)
    ptrs, cs, _keep = _frames(depth, height, width, jj)
    H, g, cost = _sums(E)
    mag = torch.empty(E, P, dtype=torch.float64)
    ok = torch.empty(E, P, dtype=torch.uint8)
    c = _cam(cam)
    p = lambda t: t.data_ptr()  # noqa: E731
    lib.mcnd_ba_geo(
        p(Gji), E, P, p(z), p(rays), p(valid), p(ptrs), cs, p(jj), int(height),
        int(width), p(c), float(term.weight), float(term.huber_m), float(term.max_m),
        float(term.max_grad), p(H), p(g), p(cost), p(mag), p(ok),
    )  # fmt: skip
    return H, g, cost, mag[ok.bool()]


def schur(lib, F, Eb, bs, bp, S4) -> None:
    """S4 (N, N, 6, 6) float64 contiguous, in place: S4[bp[b], bp[c]] -= F_b^T Eb_c for the
    coupling blocks b, c (F, Eb: (nb, M, 6)) of the same source keyframe (bs[b] == bs[c])."""
    F, Eb = _c(F, torch.float64), _c(Eb, torch.float64)
    bs, bp = _c(bs, torch.int64), _c(bp, torch.int64)
    assert S4.is_contiguous() and S4.dtype == torch.float64
    nb, M = F.shape[0], F.shape[1]
    p = lambda t: t.data_ptr()  # noqa: E731
    lib.mcnd_ba_schur(p(F), p(Eb), nb, M, p(bs), p(bp), S4.shape[0], p(S4))
