"""Mapper: Adam on the active submap's field (and optionally keyframe poses).

One `map()` call runs N iterations; each draws rays from the keyframes of
the active submap and from the current frame, renders them and minimises
the mapping loss. With `optimize_poses`, every keyframe but the first gets
an se(3) twist xi (pose <- exp(xi) pose) optimised jointly: the
mapping-side bundle adjustment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mcnd.field.hybrid import SubmapChain
from mcnd.geometry import se3
from mcnd.mapping.keyframes import KeyframeStore
from mcnd.mapping.losses import LossTerms, LossWeights, mapping_loss
from mcnd.render.rays import pixel_rays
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
        seed: int = 0,
    ):
        self.chain, self.renderer, self.store, self.weights = chain, renderer, store, weights
        self.device = chain.device
        self.K = torch.tensor(K, dtype=torch.float32, device=self.device)
        self.rays, self.current_frac = int(rays), float(current_frame_frac)
        self.lr, self.decoder_lr = lr, decoder_lr
        self.optimize_poses, self.pose_lr = optimize_poses, pose_lr
        self.gen = torch.Generator().manual_seed(seed)
        self._opts: dict[int, torch.optim.Optimizer] = {}
        self.total_iters = 0
        self.last_terms: LossTerms | None = None

    def _optimizer(self, submap: int) -> torch.optim.Optimizer:
        if submap not in self._opts:
            f = self.chain.fields[submap]
            enc = [p for n, p in f.named_parameters() if n.startswith(("tri_", "grid_"))]
            dec = [p for n, p in f.named_parameters() if n.startswith(("geo.", "col."))]
            groups = [{"params": dec, "lr": self.decoder_lr}]
            if enc:
                groups.append({"params": enc, "lr": self.lr})
            groups.append({"params": [self.renderer.log_beta], "lr": self.decoder_lr})
            self._opts[submap] = torch.optim.Adam(groups, betas=(0.9, 0.99), foreach=True)
        return self._opts[submap]

    def reset_optimizers(self) -> None:
        """Forget Adam state (after the field's parameters were replaced)."""
        self._opts.clear()

    def _current_rays(self, frame: Frame, n: int):
        H, W = frame.depth.shape
        idx = torch.randint(0, H * W, (n,), generator=self.gen)
        u, v = (idx % W).float(), (idx // W).float()
        rgb = torch.from_numpy(frame.rgb.reshape(-1, 3))[idx].float() / 255.0
        dep = torch.from_numpy(np.asarray(frame.depth, np.float32).reshape(-1))[idx]
        return torch.stack([u, v], -1), rgb, dep

    def map(self, frame: Frame, pose: np.ndarray, submap: int, iters: int) -> MapResult:
        """Run `iters` iterations on submap `submap`; frame/pose: the current frame."""
        t0, c0 = time.perf_counter(), time.process_time()
        slots = self.store.slots_of_submap(submap)
        opt = self._optimizer(submap)
        n_cur = int(round(self.rays * self.current_frac)) if slots else self.rays
        n_kf = self.rays - n_cur if slots else 0
        pose_cur = torch.tensor(pose, dtype=torch.float32, device=self.device)
        kf_poses = self.store.poses_tensor().to(self.device) if slots else None
        xi = None
        pose_opt = None
        if self.optimize_poses and kf_poses is not None and len(self.store) > 1:
            xi = torch.zeros(len(self.store), 6, device=self.device, requires_grad=True)
            pose_opt = torch.optim.Adam([xi], lr=self.pose_lr)
        fixed = torch.ones(len(self.store), 1, device=self.device)
        if len(self.store):
            fixed[0] = 0  # the first keyframe anchors the gauge
        query = lambda x, with_color=True, color_mask=None: self.chain.query(
            x, submap, with_color, color_mask
        )
        last: LossTerms | None = None
        first_loss: float | None = None
        for _ in range(iters):
            uv_c, rgb_c, dep_c = self._current_rays(frame, n_cur)
            o_c, d_c = pixel_rays(uv_c.to(self.device), self.K, pose_cur)
            o, d, rgb, dep = [o_c], [d_c], [rgb_c.to(self.device)], [dep_c.to(self.device)]
            if n_kf:
                s = self.store.sample(n_kf, slots, self.gen)
                T = kf_poses[s.slot]
                if xi is not None:
                    T = se3.exp(xi * fixed)[s.slot] @ T
                o_k, d_k = pixel_rays(s.uv, self.K, T)
                o.append(o_k), d.append(d_k), rgb.append(s.rgb), dep.append(s.depth)
            o, d, rgb, dep = (torch.cat(a) for a in (o, d, rgb, dep))
            batch = self.renderer.render(query, o, d, dep, perturb=True)
            loss, last = mapping_loss(batch, rgb, dep, self.weights)
            if first_loss is None:
                first_loss = last.total
            opt.zero_grad(set_to_none=True)
            if pose_opt is not None:
                pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if pose_opt is not None:
                pose_opt.step()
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
