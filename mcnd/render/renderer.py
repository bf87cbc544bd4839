"""Renderer: samples along rays, queries a field, composites colour and depth."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from mcnd.config import RenderConfig
from mcnd.render.rays import pixel_rays, sample_depths
from mcnd.render.volume import RenderOutput, composite, sdf_to_weights


@dataclass
class RayBatch:
    """Rendered rays with what the losses need: t (R, S) and sdf (R, S) in truncation units."""

    out: RenderOutput
    t: torch.Tensor
    sdf: torch.Tensor


class Renderer(nn.Module):
    """Holds the learnable beta (as log beta) and the sampling settings."""

    def __init__(
        self,
        n_stratified: int,
        n_surface: int,
        surface_delta: float,
        near: float,
        far: float,
        truncation: float,
        beta_init: float,
        beta_min: float,
    ):
        super().__init__()
        self.n_stratified, self.n_surface = n_stratified, n_surface
        self.delta, self.near, self.far, self.truncation = surface_delta, near, far, truncation
        self.beta_min = beta_min
        self.log_beta = nn.Parameter(torch.tensor(math.log(beta_init)))

    @property
    def beta(self) -> torch.Tensor:
        return self.log_beta.exp().clamp(min=self.beta_min)

    def render(
        self,
        query: Callable,
        origins: torch.Tensor,
        dirs: torch.Tensor,
        depth: torch.Tensor,
        perturb: bool = True,
        with_color: bool = True,
        band_color: bool = True,
        generator: torch.Generator | None = None,
    ) -> RayBatch:
        """origins, dirs: (R, 3); depth: (R,) sensor depth guiding the surface samples.

        query(points (M, 3), with_color, color_mask) -> FieldOutput (sdf in
        truncation units, rgb). With band_color, colour is decoded only for
        samples within the truncation band of rays with valid depth (and for
        every sample of rays without depth): elsewhere the weights vanish. perturb:
        jittered samples (training) drawn from `generator`, the caller's own seeded one
        (see sample_depths); without perturb nothing is drawn.
        """
        t = sample_depths(
            depth,
            self.n_stratified,
            self.n_surface,
            self.delta,
            self.near,
            self.far,
            self.truncation,
            perturb,
            generator,
        )
        R, S = t.shape
        pts = origins[:, None, :] + t[..., None] * dirs[:, None, :]
        cmask = None
        if with_color and band_color:
            valid = depth > 0
            cmask = (~valid[:, None]) | ((t - depth[:, None]).abs() <= self.truncation)
            cmask = cmask.reshape(-1)
        f = query(pts.reshape(-1, 3), with_color=with_color, color_mask=cmask)
        sdf = f.sdf.view(R, S)
        w = sdf_to_weights(sdf * self.truncation, t, self.beta)
        rgb = f.rgb.view(R, S, 3) if with_color else torch.zeros(R, S, 3, dtype=t.dtype)
        return RayBatch(composite(w, rgb, t), t, sdf)

    @torch.no_grad()
    def render_image(
        self,
        query: Callable,
        K: torch.Tensor,
        c2w: torch.Tensor,
        depth: torch.Tensor,
        chunk: int = 4096,
    ) -> RenderOutput:
        """Full image: depth (H, W) guides surface samples. Returns rgb (H, W, 3), depth (H, W)."""
        H, W = depth.shape
        v, u = torch.meshgrid(
            torch.arange(H, dtype=K.dtype, device=K.device),
            torch.arange(W, dtype=K.dtype, device=K.device),
            indexing="ij",
        )
        uv = torch.stack([u.reshape(-1), v.reshape(-1)], -1)
        d = depth.reshape(-1)
        rgbs, depths, accs = [], [], []
        for i in range(0, uv.shape[0], chunk):
            o, dr = pixel_rays(uv[i : i + chunk], K, c2w)
            rb = self.render(query, o, dr, d[i : i + chunk], perturb=False)
            rgbs.append(rb.out.rgb)
            depths.append(rb.out.depth)
            accs.append(rb.out.acc)
        return RenderOutput(
            rgb=torch.cat(rgbs).view(H, W, 3),
            depth=torch.cat(depths).view(H, W),
            weights=torch.empty(0),
            acc=torch.cat(accs).view(H, W),
        )


def make_renderer(cfg: RenderConfig, truncation: float) -> Renderer:
    return Renderer(
        cfg.n_stratified,
        cfg.n_surface,
        cfg.surface_delta_m,
        cfg.near_m,
        cfg.far_m,
        truncation,
        cfg.beta_init,
        cfg.beta_min,
    )
