"""Naive vs fast hash grid: forward+backward ms per 100k points at the preset sizes.

.venv/bin/python bench/hashgrid.py [--points 100000] [--repeat 3] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from mcnd.config import FieldConfig
from mcnd.field.hashgrid import HashGrid


def time_fwd_bwd(grid: HashGrid, x: torch.Tensor, repeat: int, point_grad: bool) -> float:
    best = math.inf
    for _ in range(repeat + 1):  # the first run warms up
        xi = x.clone().requires_grad_(point_grad)
        grid.table.grad = None
        t0 = time.perf_counter()
        y = grid(xi)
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
    scale = 100_000 / args.points
    rows = []
    for preset in ("cpu", "paper", "gpu"):
        c = FieldConfig.for_preset(preset)
        finest = int(math.ceil(args.extent_m / c.hash_finest_m))
        for nt in args.threads:
            torch.set_num_threads(nt)
            res = {}
            for naive in (True, False):
                g = HashGrid(
                    c.hash_levels, c.hash_log2_size, c.hash_features, c.hash_base_res, finest, naive
                )
                res[naive] = (
                    time_fwd_bwd(g, x, args.repeat, False) * scale,
                    time_fwd_bwd(g, x, args.repeat, True) * scale,
                )
            rows.append((preset, c.hash_levels, c.hash_log2_size, nt, res[True], res[False]))
    print(
        f"hash grid forward+backward, ms per 100k points ({args.points} timed, best of {args.repeat})"
    )
    hdr = f"{'preset':<7}{'L':>3}{'log2T':>6}{'thr':>4} | {'naive':>8}{'fast':>8}{'speedup':>8} | {'naive+dx':>9}{'fast+dx':>8}{'speedup':>8}"
    print(hdr)
    print("-" * len(hdr))
    for preset, L, lt, nt, (n0, n1), (f0, f1) in rows:
        print(
            f"{preset:<7}{L:>3}{lt:>6}{nt:>4} | {n0:>8.1f}{f0:>8.1f}{n0 / f0:>7.1f}x | {n1:>9.1f}{f1:>8.1f}{n1 / f1:>7.1f}x"
        )
    print("(+dx: also the gradient w.r.t. the points, as pose refinement needs)")


if __name__ == "__main__":
    main()
