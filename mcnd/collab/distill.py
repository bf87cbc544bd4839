"""Online distillation between two registered agents (the paper's submap fusion).

Each agent renders its own field and the peer's field (rebuilt from the
weights it received, moved into the global frame) over the overlap region
and trains ITS OWN parameters to agree:

    L = mean((c_a - c_b)^2) + mean((d_a - d_b)^2) + mean((s_a - s_b)^2)

on rays of the own keyframes that see the region (colour c, depth d by
volume rendering) and on points of the region (SDF s, in truncation
units), plus the agent's own data loss on its own keyframes, so nothing it
observed is forgotten. The peer is frozen here (its weights are a received
snapshot); the peer does the same on its side, so both move to one map.

A query is `query(x (N, 3) world, with_color=True, color_mask=None) ->
FieldOutput(sdf (N,), rgb (N, 3) | None)`, the SubmapChain's signature.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from mcnd.collab.region import OverlapRegion
from mcnd.mapping.adam import Adam

Query = Callable[..., object]


class FrameQuery:
    """A field that lives in its own frame, queried in the global frame.

    T_local_from_global (4, 4): maps global points into the field's frame
    (the inverse of that agent's T(own -> global)). SDF and colour are
    invariant under the rigid move."""

    def __init__(self, query: Query, T_local_from_global: np.ndarray):
        self.query = query
        T = torch.as_tensor(np.asarray(T_local_from_global), dtype=torch.float32)
        self.R, self.t = T[:3, :3], T[:3, 3]

    def __call__(self, x: torch.Tensor, with_color: bool = True, color_mask=None):
        R, t = self.R.to(x), self.t.to(x)
        return self.query(x @ R.T + t, with_color=with_color, color_mask=color_mask)


@dataclass
class DistillTerms:
    sdf: float
    rgb: float
    depth: float
    own: float  # the own data loss (no forgetting); 0 when not given
    total: float


@dataclass
class DistillResult:
    iters: int
    seconds: float
    disagreement_before_cm: float  # mean |s_a - s_b| * truncation on region points
    disagreement_after_cm: float
    first: DistillTerms | None
    last: DistillTerms | None


@torch.no_grad()
def disagreement_cm(own: Query, peer: Query, points: torch.Tensor, truncation_m: float) -> float:
    """Mean |s_own - s_peer| in cm at points (N, 3) (SDF in truncation units)."""
    if not len(points):
        return float("nan")
    a = own(points, with_color=False).sdf
    b = peer(points, with_color=False).sdf
    return float((a - b).abs().mean()) * truncation_m * 100


def distill_loss(
    own: Query,
    peer: Query,
    points: torch.Tensor,
    rays: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
    renderer,
    w_sdf: float = 1.0,
    w_rgb: float = 1.0,
    w_depth: float = 1.0,
    rgb_band: float = 0.3,
) -> tuple[torch.Tensor, DistillTerms]:
    """The distillation loss; gradients flow into `own` only.

    points (N, 3) global; rays: (origins (R, 3), dirs (R, 3), sensor depth (R,)) of own
    keyframes that see the region, rendered through both fields, or None. The points'
    colour term counts only points the peer puts within rgb_band (truncation units) of
    its surface: colour off surfaces is never rendered, never observed, and pulling it
    together moved the shared encodings against the SDF (`bench/distill_rounds.py` on the
    300-frame run, agent 1, one round: disagreement 0.62 -> 0.82 cm with the colour of
    every point, 0.62 -> 0.53 without)."""
    zero = torch.zeros((), dtype=points.dtype, device=points.device)
    a = own(points, with_color=True)
    with torch.no_grad():
        b = peer(points, with_color=True)
    l_sdf = ((a.sdf - b.sdf) ** 2).mean() if len(points) else zero
    l_rgb = zero
    if len(points) and a.rgb is not None:
        near = (b.sdf.abs() < rgb_band).to(a.rgb.dtype)[:, None]
        l_rgb = (near * (a.rgb - b.rgb) ** 2).sum() / (3 * near.sum()).clamp(min=1.0)
    l_depth = zero
    if rays is not None and len(rays[0]):
        o, d, dep = rays
        ra = renderer.render(own, o, d, dep, perturb=False)
        with torch.no_grad():
            rb = renderer.render(peer, o, d, dep, perturb=False)
        l_depth = ((ra.out.depth - rb.out.depth) ** 2).mean()
        l_rgb = l_rgb + ((ra.out.rgb - rb.out.rgb) ** 2).mean()
    total = w_sdf * l_sdf + w_rgb * l_rgb + w_depth * l_depth
    terms = DistillTerms(
        *(float(v.detach()) for v in (l_sdf, l_rgb, l_depth)), 0.0, float(total.detach())
    )
    return total, terms


def distill_round(
    own: Query,
    peer: Query,
    optimizer: Adam,
    region: OverlapRegion,
    renderer,
    truncation_m: float,
    iters: int,
    n_points: int,
    rng: np.random.Generator,
    rays_fn: Callable[[], tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None] | None = None,
    own_loss_fn: Callable[[], torch.Tensor] | None = None,
    band_m: float = 0.05,
    device: torch.device | str = "cpu",
) -> DistillResult:
    """`iters` steps of the own parameters on L (+ the own data loss), bounded in time by iters.

    Region points are drawn anew every step (n_points, within band_m of the region's
    voxels); rays_fn gives a fresh batch of own keyframe rays, own_loss_fn the own
    data loss (both optional)."""
    t0 = time.perf_counter()
    probe = torch.as_tensor(region.sample(4096, np.random.default_rng(0), 0.0), dtype=torch.float32)
    probe = probe.to(device)
    before = disagreement_cm(own, peer, probe, truncation_m)
    first = last = None
    for _ in range(iters):
        pts = torch.as_tensor(region.sample(n_points, rng, band_m), dtype=torch.float32)
        loss, terms = distill_loss(
            own, peer, pts.to(device), rays_fn() if rays_fn else None, renderer
        )
        if own_loss_fn is not None:
            l_own = own_loss_fn()
            loss = loss + l_own
            terms.own, terms.total = float(l_own.detach()), float(loss.detach())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        first = first or terms
        last = terms
    after = disagreement_cm(own, peer, probe, truncation_m)
    return DistillResult(iters, time.perf_counter() - t0, before, after, first, last)
