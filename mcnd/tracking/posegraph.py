"""SE(3) pose graph Gauss-Newton (world-to-camera poses, left perturbations).

An edge (i, j, Z) measures the relative pose Z = G_j G_i^-1. The residual
r = log(Z^-1 G_j G_i^-1) (6,) uses first-order Jacobians (Jr^-1 ~ I):
d r / d xi_j = Ad(Z^-1), d r / d xi_i = -Ad(Z^-1 G_j G_i^-1).

The normal equations are sparse (a pose couples only with those it shares an edge with):
they are assembled and solved as a scipy sparse matrix (SuperLU), so a graph of thousands
of keyframes costs what its edges cost (a dense (6N)^2 Hessian is 1.7 GB at N = 2400 and
its solve minutes a step).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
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
    free = (~fixed).repeat_interleave(6).cpu().numpy()
    nf = int(free.sum())
    # rows / columns of the 36 entries of each block (a, b): 6 a + (0..5), 6 b + (0..5)
    k6 = np.arange(6)
    ii_n, jj_n = ii.cpu().numpy(), jj.cpu().numpy()

    def block_index(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rows = (6 * a)[:, None, None] + k6[None, :, None]
        cols = (6 * b)[:, None, None] + k6[None, None, :]
        return np.broadcast_to(rows, (len(a), 6, 6)).ravel(), np.broadcast_to(
            cols, (len(a), 6, 6)
        ).ravel()

    pairs = [(ii_n, ii_n), (ii_n, jj_n), (jj_n, ii_n), (jj_n, jj_n)]
    rows, cols = (
        np.concatenate(x) for x in zip(*(block_index(a, b) for a, b in pairs), strict=True)
    )
    index = np.full(6 * N, -1, dtype=np.int64)
    index[free] = np.arange(nf)
    keep = (index[rows] >= 0) & (index[cols] >= 0)
    rows, cols = index[rows[keep]], index[cols[keep]]
    damp = sp.identity(nf, format="csc") * 1e-9
    for _ in range(iters):
        Gji = G[jj] @ se3.inv(G[ii])
        Zi = se3.inv(Z)
        E = Zi @ Gji
        r = se3.log(E)  # (E, 6)
        Jj = se3.adjoint(Zi)
        Ji = -se3.adjoint(E)
        JiT, JjT = Ji.transpose(-1, -2) @ info, Jj.transpose(-1, -2) @ info
        blocks = torch.cat([JiT @ Ji, JiT @ Jj, JjT @ Ji, JjT @ Jj]).cpu().numpy().ravel()
        g = torch.zeros(N, 6, dtype=G.dtype, device=G.device)
        g.index_add_(0, ii, -(JiT @ r[..., None])[..., 0])
        g.index_add_(0, jj, -(JjT @ r[..., None])[..., 0])
        if nf == 0:
            break
        Hf = sp.csc_matrix((blocks[keep], (rows, cols)), shape=(nf, nf)) + damp
        dx = np.zeros(6 * N)
        dx[free] = spla.spsolve(Hf, g.reshape(-1).cpu().numpy()[free])
        dxt = torch.as_tensor(dx, dtype=G.dtype, device=G.device)
        G = se3.exp(dxt.reshape(N, 6)) @ G
        if float(np.abs(dx).max()) < tol:
            break
    return G
