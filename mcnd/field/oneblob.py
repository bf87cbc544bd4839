"""One-blob encoding of coordinates (Mueller et al.): a Gaussian bump per axis over k bins."""

from __future__ import annotations

import torch

# torch.exp on the CPU is 10-40x slower for float32 arguments below ln(FLT_MIN) ~ -87.34
# (results that are denormal or 0) than for the others. A bin more than ~13.2 sigma from
# the coordinate gives such an argument (3 % of the (N, 3, bins) entries with 16 bins),
# and those few doubled the encoding's time. So exp(max(a, EXP_MIN)) - exp(EXP_MIN): 0
# exactly below EXP_MIN, and elsewhere the same bits as exp(a) wherever exp(a) > ~1e-30
# (exp(EXP_MIN) ~ 1.6e-38 is below half an ulp there). No mask: the clamp and the
# subtraction are two cheap passes (a mask and masked_fill cost more than they save).
EXP_MIN = -87.0
_EXP_FLOOR = torch.tensor(EXP_MIN, dtype=torch.float32).exp().item()


def _exp(a: torch.Tensor, inplace: bool) -> torch.Tensor:
    """exp of a <= 0; for float32, below EXP_MIN 0 (see EXP_MIN)."""
    if a.dtype != torch.float32:
        return a.exp_() if inplace else a.exp()
    if inplace:
        return a.clamp_(min=EXP_MIN).exp_().sub_(_EXP_FLOOR)
    return a.clamp(min=EXP_MIN).exp() - _EXP_FLOOR


def oneblob(x: torch.Tensor, bins: int) -> torch.Tensor:
    """x: (N, D) in [-1, 1] -> (N, D * bins); bin centres evenly in [0, 1], sigma = 1 / bins."""
    centres = (torch.arange(bins, dtype=x.dtype, device=x.device) + 0.5) / bins
    if x.requires_grad and torch.is_grad_enabled():
        u = ((x + 1) * 0.5).clamp(0.0, 1.0)
        d = (u[..., None] - centres) * bins  # distance in units of sigma
        return _exp(-0.5 * d * d, inplace=False).reshape(x.shape[0], -1)
    # in place where no gradient is needed: one (N, D, bins) buffer instead of five (each
    # a fresh allocation that page-faults: 3x faster on the CPU; the same bits, as the
    # factor 0.5 rounds nothing)
    u = ((x + 1) * 0.5).clamp_(0.0, 1.0)
    d = (u[..., None] - centres).mul_(bins)
    return _exp(d.mul_(d).mul_(-0.5), inplace=True).reshape(x.shape[0], -1)
