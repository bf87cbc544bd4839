"""Mapper: Adam on the submaps' fields (and optionally keyframe poses).

One `map()` call runs N iterations; each draws rays from every keyframe and
from the current frame (optionally biased to pixels that show new content),
renders them through the chain's blended query and minimises the mapping
loss: every submap a ray's samples fall in is trained on them, including an
inactive submap the camera revisits. The number of iterations grows, up to
`max_iters`, when the first iteration's loss is high against the running
level of earlier keyframes' first losses (the map is new there). With `local` and
several submaps, only the submaps the current frame observes (its depth and camera)
are trained, from the keyframes that observe them: the other submaps keep what they
learnt (no gradient, no Adam step). With `local_rays` (the default) they are not
consulted either: rays are rendered through the trained submaps alone, and a keyframe
ray that ends in another submap supervises only the free space it crossed in them (no
colour, depth or band terms: the surface is not theirs); rays that miss them are not
drawn. The cost of an iteration then follows the submaps the camera sees, not the ones
its rays cross (a camera coming back along a mapped corridor looks through several).
With `optimize_poses`, every keyframe but the first gets an se(3) twist xi (pose <- exp(xi) pose)
optimised jointly: the mapping-side bundle adjustment.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import dataclass, field

import numpy as np
import torch

from mcnd.field.bounds import Box, backproject, depths_inside, segments_hit
from mcnd.field.hybrid import SubmapChain
from mcnd.geometry import se3
from mcnd.mapping.adam import Adam
from mcnd.mapping.keyframes import KeyframeStore, RaySample
from mcnd.mapping.losses import LossTerms, LossWeights, mapping_loss
from mcnd.render.rays import first_surface, pixel_rays
from mcnd.render.renderer import Renderer
from mcnd.types import Frame


@dataclass
class MapResult:
    iters: int
    loss: float | None
    loss_first: float | None
    terms: LossTerms | None
    seconds: float
    cpu_seconds: float
    pose_updates: dict[int, np.ndarray] = field(default_factory=dict)


def adaptive_iters(
    iters: int, max_iters: int | None, first_loss: float, level: float | None
) -> int:
    """Iterations for a keyframe: `iters`, scaled up by how far its first loss exceeds
    the running level of earlier first losses (new content), at most `max_iters`."""
    if max_iters is None or max_iters <= iters or level is None or level <= 0:
        return iters
    return int(min(max_iters, max(iters, round(iters * first_loss / level))))


class Mapper:
    """Optimises a SubmapChain's active field from a KeyframeStore."""

    def __init__(
        self,
        chain: SubmapChain,
        renderer: Renderer,
        store: KeyframeStore,
        K: np.ndarray,
        weights: LossWeights,
        *,
        rays: int,
        current_frame_frac: float,
        lr: float,
        decoder_lr: float,
        optimize_poses: bool,
        pose_lr: float,
        local: bool = True,
        local_rays: bool = True,
        seed: int = 0,
    ):
        self.chain, self.renderer, self.store, self.weights = chain, renderer, store, weights
        self.device = chain.device
        self.K = torch.tensor(K, dtype=torch.float32, device=self.device)
        self.rays, self.current_frac = int(rays), float(current_frame_frac)
        self.lr, self.decoder_lr = lr, decoder_lr
        self.optimize_poses, self.pose_lr = optimize_poses, pose_lr
        self.local, self.local_rays = bool(local), bool(local_rays)
        self.gen = torch.Generator().manual_seed(seed)
        self._opts: dict[int, Adam] = {}
        self._beta_opt: Adam | None = None
        self.loss_level: float | None = None  # running mean of keyframes' first losses
        self.total_iters = 0
        self.last_terms: LossTerms | None = None

    def _optimizer(self, submap: int) -> Adam:
        if submap not in self._opts:
            f = self.chain.fields[submap]
            enc, dec = f.encoding_parameters(), f.decoder_parameters()
            groups = [{"params": dec, "lr": self.decoder_lr}]
            if enc:
                groups.append({"params": enc, "lr": self.lr})
            # fused: one kernel over all tensors (CPU too), 5x faster than foreach for
            # the hash tables, whose every entry Adam moves each step
            self._opts[submap] = Adam(groups, betas=(0.9, 0.99), fused=True)
        return self._opts[submap]

    def _beta_optimizer(self) -> Adam:
        if self._beta_opt is None:
            self._beta_opt = Adam([self.renderer.log_beta], lr=self.decoder_lr, betas=(0.9, 0.99))
        return self._beta_opt

    def reset_optimizers(self, submap: int | None = None) -> None:
        """Forget Adam state (after the fields' parameters, or submap's, were replaced)."""
        if submap is None:
            self._opts.clear()
            self._beta_opt = None
        else:
            self._opts.pop(submap, None)

    def state_dict(self) -> dict:
        """Adam states (per submap, and beta's), the ray generator and the running levels."""
        return {
            "opts": {k: o.state_dict() for k, o in self._opts.items()},
            "beta_opt": None if self._beta_opt is None else self._beta_opt.state_dict(),
            "gen": self.gen.get_state(),
            "loss_level": self.loss_level,
            "total_iters": self.total_iters,
            "last_terms": self.last_terms,
        }

    def load_state_dict(self, s: dict) -> None:
        """Continue from state_dict(); the chain's fields must already hold their restored
        parameters (the optimisers are rebuilt on them, then given their moments)."""
        self.reset_optimizers()
        for k, sd in s["opts"].items():
            self._optimizer(int(k)).load_state_dict(sd)
        if s["beta_opt"] is not None:
            self._beta_optimizer().load_state_dict(s["beta_opt"])
        self.gen.set_state(s["gen"])
        self.loss_level, self.total_iters = s["loss_level"], int(s["total_iters"])
        self.last_terms = s["last_terms"]

    def _current_rays(self, frame: Frame, n: int, pixel_weights: torch.Tensor | None = None):
        H, W = frame.depth.shape
        if pixel_weights is not None:
            idx = torch.multinomial(pixel_weights, n, replacement=True, generator=self.gen)
        else:
            idx = torch.randint(0, H * W, (n,), generator=self.gen)
        u, v = (idx % W).float(), (idx // W).float()
        rgb = torch.from_numpy(frame.rgb.reshape(-1, 3))[idx].float() / 255.0
        dep = torch.from_numpy(np.asarray(frame.depth, np.float32).reshape(-1))[idx]
        return torch.stack([u, v], -1), rgb, dep

    def _rays_through(
        self, n: int, slots: list[int], kf_poses: torch.Tensor, boxes: list[Box]
    ) -> tuple[RaySample, torch.Tensor]:
        """Up to n keyframe rays from `slots` (drawn from 2n) that reach one of `boxes` (the
        trained submaps') before their sensor depth + truncation, and (R,) bool: which of
        them end there (their surface lies in one). Rendered within the trained submaps
        alone (the others are not consulted), a ray that ends elsewhere supervises only the
        free space it crossed; a ray that misses them all would train nothing."""
        s = self.store.sample(2 * n, slots, self.gen)
        o, d = pixel_rays(s.uv, self.K, kf_poses[s.slot])
        valid = s.depth > 0
        ends = (depths_inside(boxes, o + s.depth[:, None] * d) >= 0).any(0) & valid
        r = self.renderer
        meets = segments_hit(boxes, o, d, r.near, s.depth + r.truncation) & valid
        keep = (ends | meets).nonzero()[:, 0][:n]
        return RaySample(s.slot[keep], s.uv[keep], s.rgb[keep], s.depth[keep]), ends[keep]

    def observed_submaps(self, frame: Frame, pose: np.ndarray) -> list[int]:
        """Submaps whose boxes hold the camera or any of frame's depth points (stride 8)."""
        pts = backproject(frame.depth, self.store.intr, pose, stride=8)
        x = torch.as_tensor(np.concatenate([pts, pose[None, :3, 3]]), dtype=torch.float64)
        return self.chain.touched(x)

    def refine(
        self,
        iters: int,
        lr_scale: float = 1.0,
        hard: torch.Tensor | None = None,
        hard_frac: float = 0.0,
        rays: int | None = None,
    ) -> MapResult:
        """`iters` iterations on every submap with all the rays from the keyframe store
        (no current frame), at lr_scale times the encoders' and decoders' steps: the
        end-of-run refinement over all own keyframes. The Adam moments are kept.
        hard: (N, 2) (slot, sample-grid pixel) pairs (floater_pixels) from which hard_frac
        of each iteration's rays are drawn, the rest uniformly. rays: rays an iteration
        (None: the mapper's `rays`)."""
        if iters <= 0 or not len(self.store):
            return MapResult(0, None, None, None, 0.0, 0.0)
        with ExitStack() as scaled:
            for k in range(len(self.chain)):
                scaled.enter_context(self._optimizer(k).lr_scaled(lr_scale))
            use = hard is not None and len(hard) > 0 and hard_frac > 0
            return self.map(
                None, None, iters, hard=hard if use else None, hard_frac=hard_frac, rays=rays
            )

    @torch.no_grad()
    def floater_pixels(self, margin_m: float, step: int = 1, samples: int = 32):
        """(N, 2) (slot, sample-grid pixel) of the keyframe pixels whose depth is valid and
        where the field's first surface along the ray (first_crossing from the renderer's
        near to far) lies more than margin_m in front of it: a floater the sensor saw
        through, or a surface drawn too far forward. step: only every step-th row and column
        of the sample grid is cast."""
        uv, depth = self.store.sample_pixels()
        cast = self.store.sample_grid_pixels(step)
        uv, depth = uv[cast], depth[:, cast]
        poses = self.store.poses_tensor().to(self.device)
        out = []
        for slot in range(len(self.store)):
            o, d = pixel_rays(uv, self.K, poses[slot])
            z = first_surface(self.chain, o, d, self.renderer.near, self.renderer.far, samples)
            dep = depth[slot].float()
            out.append((dep > 0) & (z > 0) & (z < dep - margin_m))
        if not out:
            return torch.zeros(0, 2, dtype=torch.int64)
        hit = torch.stack(out).nonzero()
        return torch.stack([hit[:, 0], cast[hit[:, 1]]], 1)

    def map(
        self,
        frame: Frame | None,
        pose: np.ndarray | None,
        iters: int,
        max_iters: int | None = None,
        pixel_weights: torch.Tensor | None = None,
        hard: torch.Tensor | None = None,
        hard_frac: float = 0.0,
        rays: int | None = None,
    ) -> MapResult:
        """Run `iters` iterations (up to `max_iters` where the first loss says the map is
        new there) on every submap the rays reach; frame/pose: the current frame (None:
        every ray from the keyframe store, every submap trained); pixel_weights: (H * W,)
        non-negative sampling weights of its pixels, or None; hard: (N, 2) (slot, sample-grid
        pixel) pairs from which hard_frac of the keyframe rays are drawn (refine); rays: rays
        an iteration (None: the mapper's `rays`)."""
        t0, c0 = time.perf_counter(), time.process_time()
        slots = list(range(len(self.store)))
        train: list[int] | None = None
        if frame is not None and self.local and len(self.chain) > 1:
            train = self.observed_submaps(frame, pose)
            boxes = [(self.chain.boxes[k].lo, self.chain.boxes[k].hi) for k in train]
            slots = self.store.slots_seeing(boxes)
        stepped = list(range(len(self.chain))) if train is None else train
        within = train if self.local_rays else None  # the only submaps consulted
        trained = [self.chain.boxes[k] for k in within] if within is not None else []
        opts = {k: self._optimizer(k) for k in stepped}
        beta_opt = self._beta_optimizer()
        n_rays = self.rays if rays is None else int(rays)
        if frame is None:
            n_cur = 0
        else:
            n_cur = int(round(n_rays * self.current_frac)) if slots else n_rays
        n_kf = n_rays - n_cur if slots else 0
        pose_cur = (
            None if pose is None else torch.tensor(pose, dtype=torch.float32, device=self.device)
        )
        kf_poses = self.store.poses_tensor().to(self.device) if slots else None
        xi = None
        pose_opt = None
        if self.optimize_poses and kf_poses is not None and len(self.store) > 1:
            xi = torch.zeros(len(self.store), 6, device=self.device, requires_grad=True)
            pose_opt = Adam([xi], lr=self.pose_lr)
        fixed = torch.ones(len(self.store), 1, device=self.device)
        if len(self.store):
            fixed[0] = 0  # the first keyframe anchors the gauge
        query = lambda x, with_color=True, color_mask=None: self.chain.query(
            x, None, with_color, color_mask, train, within
        )
        last: LossTerms | None = None
        first_loss: float | None = None
        total = iters
        it = 0
        while it < total:
            o, d, rgb, dep, ends = [], [], [], [], []
            if n_cur:
                uv_c, rgb_c, dep_c = self._current_rays(frame, n_cur, pixel_weights)
                o_c, d_c = pixel_rays(uv_c.to(self.device), self.K, pose_cur)
                o, d, rgb, dep = [o_c], [d_c], [rgb_c.to(self.device)], [dep_c.to(self.device)]
                ends.append(torch.ones(len(o_c), dtype=torch.bool, device=self.device))
            if n_kf:
                n_h = int(round(n_kf * hard_frac)) if hard is not None else 0
                if within is None:
                    s = self.store.sample(n_kf - n_h, slots, self.gen)
                else:
                    s, e = self._rays_through(n_kf - n_h, slots, kf_poses, trained)
                    ends.append(e)
                if n_h:
                    ends.append(torch.ones(n_h, dtype=torch.bool, device=self.device))
                    j = torch.randint(0, len(hard), (n_h,), generator=self.gen)
                    h = self.store.pixels(hard[j, 0], hard[j, 1])
                    s = RaySample(
                        torch.cat([s.slot, h.slot]),
                        torch.cat([s.uv, h.uv]),
                        torch.cat([s.rgb, h.rgb]),
                        torch.cat([s.depth, h.depth]),
                    )
                T = kf_poses[s.slot]
                if xi is not None:
                    T = se3.exp(xi * fixed)[s.slot] @ T
                o_k, d_k = pixel_rays(s.uv, self.K, T)
                o.append(o_k), d.append(d_k), rgb.append(s.rgb), dep.append(s.depth)
            o, d, rgb, dep = (torch.cat(a) for a in (o, d, rgb, dep))
            batch = self.renderer.render(query, o, d, dep, perturb=True, generator=self.gen)
            surface = torch.cat(ends) if within is not None else None
            loss, last = mapping_loss(batch, rgb, dep, self.weights, surface)
            if first_loss is None:
                first_loss = last.total
                total = adaptive_iters(iters, max_iters, first_loss, self.loss_level)
            for opt in opts.values():
                opt.zero_grad(set_to_none=True)
            beta_opt.zero_grad(set_to_none=True)
            if pose_opt is not None:
                pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            for k, opt in opts.items():  # only the submaps the rays reached
                if any(p.grad is not None for p in self.chain.fields[k].geo.parameters()):
                    opt.step()
            beta_opt.step()
            if pose_opt is not None:
                pose_opt.step()
            it += 1
        iters = total
        if first_loss is not None and max_iters is not None:
            lv = self.loss_level
            self.loss_level = first_loss if lv is None else 0.8 * lv + 0.2 * first_loss
        updates: dict[int, np.ndarray] = {}
        if xi is not None:
            with torch.no_grad():
                new = (se3.exp(xi * fixed) @ kf_poses).double().cpu().numpy()
            for slot, kf_id in enumerate(list(self.store.ids)):
                if slot > 0:
                    self.store.set_pose(kf_id, new[slot])
                    updates[kf_id] = new[slot]
        self.total_iters += iters
        if last is not None:
            self.last_terms = last
        return MapResult(
            iters=iters,
            loss=last.total if last else None,
            loss_first=first_loss,
            terms=last,
            seconds=time.perf_counter() - t0,
            cpu_seconds=time.process_time() - c0,
            pose_updates=updates,
        )
