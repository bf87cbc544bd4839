"""Mapping losses: colour, depth, SDF inside the truncation band (middle and tail), free space."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mcnd.config import MappingConfig
from mcnd.render.renderer import RayBatch


@dataclass(frozen=True)
class LossWeights:
    rgb: float
    depth: float
    sdf_middle: float
    sdf_tail: float
    free: float
    truncation: float

    @classmethod
    def from_config(cls, cfg: MappingConfig) -> LossWeights:
        return cls(
            cfg.w_rgb, cfg.w_depth, cfg.w_sdf_middle, cfg.w_sdf_tail, cfg.w_free, cfg.truncation_m
        )


@dataclass
class LossTerms:
    """Unweighted loss terms (floats) and the weighted total."""

    total: float
    rgb: float
    depth: float
    sdf_middle: float
    sdf_tail: float
    free: float


def _masked_mean(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return (x * m).sum() / m.sum().clamp(min=1)


def sdf_losses(
    sdf: torch.Tensor,
    t: torch.Tensor,
    depth: torch.Tensor,
    tr: float,
    surface: torch.Tensor | None = None,
):
    """Per-sample SDF supervision from sensor depth along the ray.

    sdf: (R, S) predicted, truncation units; t: (R, S) sample depths; depth:
    (R,) sensor depth (0 invalid). Inside the band |D - t| <= tr the target is
    (D - t) / tr, split into the middle (|D - t| <= 0.4 tr) and the tail; in
    front of the band (t < D - tr) the target is 1 (free space). surface: (R,) bool,
    False for rays whose surface the queried field does not hold (only their free space
    is supervised); None: all True.
    Returns (middle, tail, free) mean squared errors.
    """
    valid = (depth > 0)[:, None]
    diff = depth[:, None] - t
    has = valid if surface is None else valid & surface[:, None]
    band = has & (diff.abs() <= tr)
    middle = band & (diff.abs() <= 0.4 * tr)
    tail = band & ~middle
    front = valid & (diff > tr)
    err = (sdf - diff / tr) ** 2
    return (
        _masked_mean(err, middle.float()),
        _masked_mean(err, tail.float()),
        _masked_mean((sdf - 1) ** 2, front.float()),
    )


def mapping_loss(
    batch: RayBatch,
    rgb_gt: torch.Tensor,
    depth_gt: torch.Tensor,
    w: LossWeights,
    surface: torch.Tensor | None = None,
) -> tuple[torch.Tensor, LossTerms]:
    """batch: rendered rays; rgb_gt (R, 3) in [0, 1]; depth_gt (R,) (0 invalid); surface:
    (R,) bool, False for rays that only pass through the queried field (their surface lies
    in a submap it does not consult): colour, depth and the band terms leave them out, the
    free-space term keeps them; None: all True."""
    valid = (depth_gt > 0).float()
    if surface is None:
        l_rgb = (batch.out.rgb - rgb_gt).abs().mean()
    else:
        valid = valid * surface.float()
        l_rgb = _masked_mean((batch.out.rgb - rgb_gt).abs().mean(-1), surface.float())
    l_depth = _masked_mean((batch.out.depth - depth_gt) ** 2, valid)
    l_mid, l_tail, l_free = sdf_losses(batch.sdf, batch.t, depth_gt, w.truncation, surface)
    total = (
        w.rgb * l_rgb
        + w.depth * l_depth
        + w.sdf_middle * l_mid
        + w.sdf_tail * l_tail
        + w.free * l_free
    )
    vals = torch.stack([total, l_rgb, l_depth, l_mid, l_tail, l_free]).detach().tolist()
    terms = LossTerms(*vals)
    return total, terms
