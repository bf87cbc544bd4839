"""One-blob encoding of coordinates (Mueller et al.): a Gaussian bump per axis over k bins."""

from __future__ import annotations

import torch


def oneblob(x: torch.Tensor, bins: int) -> torch.Tensor:
    """x: (N, D) in [-1, 1] -> (N, D * bins); bin centres evenly in [0, 1], sigma = 1 / bins."""
    u = ((x + 1) * 0.5).clamp(0.0, 1.0)
    centres = (torch.arange(bins, dtype=x.dtype, device=x.device) + 0.5) / bins
    d = (u[..., None] - centres) * bins  # distance in units of sigma
    return torch.exp(-0.5 * d * d).reshape(x.shape[0], -1)
