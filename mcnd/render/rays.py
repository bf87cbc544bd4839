"""Camera rays of pixels, stratified and depth-guided samples along them.

Rays are parametrised by z-depth: point = origin + t * dir with dir =
R K^-1 [u, v, 1], so t equals the camera-frame depth of the sample.
"""

from __future__ import annotations

import torch


def pixel_rays(uv: torch.Tensor, K: torch.Tensor, c2w: torch.Tensor):
    """uv: (R, 2) pixel coords; K: (3, 3); c2w: (R, 4, 4) or (4, 4).

    Returns origins (R, 3), dirs (R, 3) with camera-frame z = 1.
    """
    d_cam = torch.stack(
        [(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], torch.ones_like(uv[:, 0])],
        -1,
    )
    if c2w.dim() == 2:
        c2w = c2w.expand(uv.shape[0], 4, 4)
    dirs = (c2w[:, :3, :3] @ d_cam[..., None])[..., 0]
    return c2w[:, :3, 3], dirs


def _uniform(
    shape: tuple[int, int], like: torch.Tensor, generator: torch.Generator | None
) -> torch.Tensor:
    """U[0, 1) of `shape`, dtype and device of `like`, drawn from `generator` on its own
    device (a CPU generator serves a CUDA run: drawn there, then moved; None: the global
    RNG of like's device)."""
    dev = like.device if generator is None else generator.device
    return torch.rand(shape, generator=generator, dtype=like.dtype, device=dev).to(like.device)


def sample_depths(
    depth: torch.Tensor,
    n_stratified: int,
    n_surface: int,
    delta: float,
    near: float,
    far: float,
    truncation: float,
    perturb: bool = True,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Sorted sample depths per ray.

    depth: (R,) sensor depth, 0 = invalid. Stratified samples cover [near,
    d + truncation] where depth is valid (else [near, far]); n_surface
    samples lie in [d - delta, d + delta] (at stratified positions for
    invalid rays). Returns t: (R, n_stratified + n_surface), ascending.
    perturb: jittered positions drawn from `generator` (the caller's own seeded one, so
    nothing else that draws torch's global RNG moves them; None: the global RNG), else
    the bins' centres and no draw.
    """
    R = depth.shape[0]
    valid = depth > 0
    hi = torch.where(valid, depth + truncation, torch.full_like(depth, far)).clamp(min=near + 1e-3)
    bins = torch.linspace(0, 1, n_stratified + 1, dtype=depth.dtype, device=depth.device)
    jitter = _uniform((R, n_stratified), depth, generator) if perturb else 0.5
    s = bins[:-1] + (bins[1:] - bins[:-1]) * jitter
    t_strat = near + (hi - near)[:, None] * s
    if n_surface > 0:
        if perturb:
            off = (_uniform((R, n_surface), depth, generator) * 2 - 1) * delta
        else:
            off = torch.linspace(-delta, delta, n_surface, dtype=depth.dtype, device=depth.device)
            off = off.expand(R, n_surface)
        t_surf = (depth[:, None] + off).clamp(min=near)
        u = _uniform((R, n_surface), depth, generator) if perturb else 0.5
        t_fill = near + (hi - near)[:, None] * u
        t_surf = torch.where(valid[:, None], t_surf, t_fill)
        t = torch.cat([t_strat, t_surf], -1)
    else:
        t = t_strat
    return t.sort(-1).values


@torch.no_grad()
def first_crossing(
    sdf_at, near: float, far: float, n_rays: int, samples: int = 32, refine: int = 2
) -> torch.Tensor:
    """Depth (R,) of the first + to - sign change of sdf_at((R, S) depths) -> (R, S) along
    R rays: `samples` depths from near to far, then `refine` false-position steps inside
    the first change; 0 where there is none (Fusion.rendered_views casts a peer with it)."""
    t = torch.linspace(near, far, samples)
    sdf = sdf_at(t.expand(n_rays, samples))
    cross = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
    has = cross.any(1)
    i = cross.float().argmax(1)
    s0, s1 = sdf.gather(1, i[:, None])[:, 0], sdf.gather(1, i[:, None] + 1)[:, 0]
    z0, z1 = t[i], t[i + 1]
    for it in range(refine + 1):  # s(z0) > 0 >= s(z1)
        z = z0 + (z1 - z0) * s0 / (s0 - s1).clamp(min=1e-6)
        if it == refine:
            break
        sz = sdf_at(z[:, None])[:, 0]
        front = sz > 0
        z0, s0 = torch.where(front, z, z0), torch.where(front, sz, s0)
        z1, s1 = torch.where(front, z1, z), torch.where(front, s1, sz)
    return torch.where(has, z, torch.zeros_like(z))


@torch.no_grad()
def first_surface(
    chain,
    o: torch.Tensor,
    d: torch.Tensor,
    near: float,
    far: float,
    samples: int = 32,
    refine: int = 2,
    chunk: int = 65536,
) -> torch.Tensor:
    """Depth (R,) of the first surface of chain's SDF (SubmapChain.query) along R rays
    o + z d (o, d (R, 3)): first_crossing with the field queried in chunks of points."""

    def sdf_at(z):  # (R, S) depths -> (R, S) sdf
        pts = (o[:, None, :] + z[..., None] * d[:, None, :]).reshape(-1, 3)
        q = [chain.query(c, None, with_color=False).sdf for c in pts.split(chunk)]
        return torch.cat(q).view(z.shape)

    return first_crossing(sdf_at, near, far, len(o), samples, refine)
