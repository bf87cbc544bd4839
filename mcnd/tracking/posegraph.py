"""SE(3) pose graph Gauss-Newton (world-to-camera poses, left perturbations).

An edge (i, j, Z) measures the relative pose Z = G_j G_i^-1. The residual
r = log(Z^-1 G_j G_i^-1) (6,) uses first-order Jacobians (Jr^-1 ~ I):
d r / d xi_j = Ad(Z^-1), d r / d xi_i = -Ad(Z^-1 G_j G_i^-1).
"""

from __future__ import annotations

import torch

from mcnd.geometry import se3


def pose_graph_optimise(
    G: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    Z: torch.Tensor,
    info: torch.Tensor,
    fixed: torch.Tensor,
    iters: int = 10,
    tol: float = 1e-10,
) -> torch.Tensor:
    """Optimise poses G (N, 4, 4) given edges ii, jj (E,), measurements Z (E, 4, 4)
    and information (E, 6, 6); fixed (N,) bool poses stay put. Returns new G."""
    N = G.shape[0]
    free = (~fixed).repeat_interleave(6)
    for _ in range(iters):
        Gji = G[jj] @ se3.inv(G[ii])
        Zi = se3.inv(Z)
        E = Zi @ Gji
        r = se3.log(E)  # (E, 6)
        Jj = se3.adjoint(Zi)
        Ji = -se3.adjoint(E)
        H = torch.zeros(N, N, 6, 6, dtype=G.dtype, device=G.device)
        JiT, JjT = Ji.transpose(-1, -2) @ info, Jj.transpose(-1, -2) @ info
        H.index_put_((ii, ii), JiT @ Ji, accumulate=True)
        H.index_put_((ii, jj), JiT @ Jj, accumulate=True)
        H.index_put_((jj, ii), JjT @ Ji, accumulate=True)
        H.index_put_((jj, jj), JjT @ Jj, accumulate=True)
        g = torch.zeros(N, 6, dtype=G.dtype, device=G.device)
        g.index_add_(0, ii, -(JiT @ r[..., None])[..., 0])
        g.index_add_(0, jj, -(JjT @ r[..., None])[..., 0])
        H = H.permute(0, 2, 1, 3).reshape(6 * N, 6 * N)
        Hf = H[free][:, free]
        Hf = Hf + 1e-9 * torch.eye(Hf.shape[0], dtype=G.dtype, device=G.device)
        dx = torch.zeros(6 * N, dtype=G.dtype, device=G.device)
        dx[free] = torch.linalg.solve(Hf, g.reshape(-1)[free])
        G = se3.exp(dx.reshape(N, 6)) @ G
        if float(dx.abs().max()) < tol:
            break
    return G
