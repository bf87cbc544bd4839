"""Naive vs fast hash grid: forward+backward ms per 100k points at the preset sizes.

Columns: naive (autograd through per-level gathers), fused (the torch custom Function,
_HashEncode), C (mcnd/field/native.c, used on the CPU when the points need no gradient:
mapping; "-" without a C compiler or with MCND_NATIVE=0); +dx: with the point gradient
too (pose refinement), which the C kernels do not give (fused runs).

.venv/bin/python bench/hashgrid.py [--points 100000] [--repeat 3] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from mcnd.config import FieldConfig
from mcnd.field import native
from mcnd.field.hashgrid import HashGrid, _HashEncode, hash_encode


def time_fwd_bwd(
    grid: HashGrid, x: torch.Tensor, repeat: int, point_grad: bool, fused: bool = False
) -> float:
    best = math.inf
    for _ in range(repeat + 1):  # the first run warms up
        xi = x.clone().requires_grad_(point_grad)
        grid.table.grad = None
        t0 = time.perf_counter()
        if fused:  # the torch Function even where the C kernels would run
            y = _HashEncode.apply(xi, grid.table, grid.res, grid.dense)
        elif grid.naive:
            y = grid(xi)
        else:
            y = hash_encode(xi, grid.table, grid.res, grid.dense)
        y.sum().backward()
        best = min(best, time.perf_counter() - t0)
    return best * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--extent-m", type=float, default=8.0, help="box edge (finest res = extent/finest_m)"
    )
    args = ap.parse_args()
    torch.manual_seed(0)
    x = torch.rand(args.points, 3) * 2 - 1
    has_c = native.kernels() is not None
    scale = 100_000 / args.points
    rows = []
    for preset in ("cpu", "paper", "gpu"):
        c = FieldConfig.for_preset(preset)
        finest = int(math.ceil(args.extent_m / c.hash_finest_m))
        for nt in args.threads:
            torch.set_num_threads(nt)
            args_ = (c.hash_levels, c.hash_log2_size, c.hash_features, c.hash_base_res, finest)
            naive, fast = HashGrid(*args_, naive=True), HashGrid(*args_)
            n0 = time_fwd_bwd(naive, x, args.repeat, False) * scale
            n1 = time_fwd_bwd(naive, x, args.repeat, True) * scale
            f0 = time_fwd_bwd(fast, x, args.repeat, False, fused=True) * scale
            f1 = time_fwd_bwd(fast, x, args.repeat, True, fused=True) * scale
            c0 = time_fwd_bwd(fast, x, args.repeat, False) * scale if has_c else None
            rows.append((preset, c.hash_levels, c.hash_log2_size, nt, (n0, f0, c0), (n1, f1)))
    print(
        f"hash grid forward+backward, ms per 100k points ({args.points} timed, best of {args.repeat})"
    )
    hdr = (
        f"{'preset':<7}{'L':>3}{'log2T':>6}{'thr':>4} | {'naive':>8}{'fused':>8}{'C':>8}"
        f"{'C/fused':>8} | {'naive+dx':>9}{'fused+dx':>9}{'speedup':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for preset, L, lt, nt, (n0, f0, c0), (n1, f1) in rows:
        cs = f"{c0:>8.1f}{f0 / c0:>7.1f}x" if c0 is not None else f"{'-':>8}{'-':>8}"
        print(
            f"{preset:<7}{L:>3}{lt:>6}{nt:>4} | {n0:>8.1f}{f0:>8.1f}{cs} | "
            f"{n1:>9.1f}{f1:>9.1f}{n1 / f1:>7.1f}x"
        )
    print("(+dx: also the gradient w.r.t. the points, as pose refinement needs)")


if __name__ == "__main__":
    main()
