"""Keyframe database: downsampled pixels (RGB, depth) and the pose of each keyframe.

Memory is bounded by `max_keyframes`: past it, a random keyframe other than
the first and the newest is evicted. `nbytes()` reports what is held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcnd.types import Frame, Intrinsics


@dataclass
class RaySample:
    """Sampled keyframe pixels: slot (R,) into the store, uv (R, 2) full-res pixel coords,
    rgb (R, 3) in [0, 1], depth (R,) metres (0 invalid)."""

    slot: torch.Tensor
    uv: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor


class KeyframeStore:
    """Keyframes of one agent: pixels on a stride grid (offset stride // 2), poses, submaps."""

    def __init__(
        self, intr: Intrinsics, stride: int, max_keyframes: int, device: torch.device | str = "cpu"
    ):
        self.intr, self.stride, self.max_keyframes = intr, int(stride), int(max_keyframes)
        self.device = torch.device(device)
        o = self.stride // 2
        vs = np.arange(o, intr.height, self.stride)
        us = np.arange(o, intr.width, self.stride)
        self.grid_hw = (len(vs), len(us))
        v, u = np.meshgrid(vs, us, indexing="ij")
        self.uv = torch.tensor(np.stack([u.ravel(), v.ravel()], -1), dtype=torch.float32)
        self.uv = self.uv.to(self.device)
        self.ids: list[int] = []
        self.submaps: list[int] = []
        self._rgb: list[torch.Tensor] = []  # (P, 3) uint8
        self._depth: list[torch.Tensor] = []  # (P,) float32
        self._poses: list[np.ndarray] = []  # (4, 4) float64 c2w
        self.evicted = 0
        self._rng = np.random.default_rng(0)

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, kf_id: int, frame: Frame, pose: np.ndarray, submap: int = 0) -> None:
        """Store frame's pixels on the stride grid and its (4, 4) c2w pose."""
        o, s = self.stride // 2, self.stride
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb[o::s, o::s])).reshape(-1, 3)
        dep = torch.from_numpy(np.ascontiguousarray(frame.depth[o::s, o::s], np.float32))
        self.ids.append(int(kf_id))
        self.submaps.append(int(submap))
        self._rgb.append(rgb.to(self.device))
        self._depth.append(dep.reshape(-1).to(self.device))
        self._poses.append(np.asarray(pose, np.float64).copy())
        if len(self.ids) > self.max_keyframes:
            victim = int(self._rng.integers(1, len(self.ids) - 1))
            for lst in (self.ids, self.submaps, self._rgb, self._depth, self._poses):
                del lst[victim]
            self.evicted += 1

    def slot_of(self, kf_id: int) -> int | None:
        try:
            return self.ids.index(int(kf_id))
        except ValueError:
            return None

    def pose(self, slot: int) -> np.ndarray:
        return self._poses[slot]

    def set_pose(self, kf_id: int, pose: np.ndarray) -> bool:
        """Replace a keyframe's pose; False when it is not (or no longer) held."""
        slot = self.slot_of(kf_id)
        if slot is None:
            return False
        self._poses[slot] = np.asarray(pose, np.float64).copy()
        return True

    def poses(self) -> dict[int, np.ndarray]:
        return {k: p.copy() for k, p in zip(self.ids, self._poses, strict=True)}

    def poses_tensor(self, dtype=torch.float32) -> torch.Tensor:
        """(K, 4, 4) c2w poses in slot order."""
        return torch.tensor(np.stack(self._poses), dtype=dtype, device=self.device)

    def depth_image(self, slot: int) -> torch.Tensor:
        """(h, w) downsampled depth of one keyframe."""
        return self._depth[slot].view(*self.grid_hw)

    def slots_of_submap(self, submap: int) -> list[int]:
        return [i for i, s in enumerate(self.submaps) if s == submap]

    def sample(self, n: int, slots: list[int], gen: torch.Generator) -> RaySample:
        """n pixels uniformly over the given keyframe slots."""
        P = self.uv.shape[0]
        pick = torch.randint(0, len(slots), (n,), generator=gen)
        slot = torch.as_tensor(slots, dtype=torch.int64)[pick].to(self.device)
        pix = torch.randint(0, P, (n,), generator=gen).to(self.device)
        rgb = torch.stack(self._rgb)[slot, pix].float() / 255.0
        depth = torch.stack(self._depth)[slot, pix]
        return RaySample(slot, self.uv[pix], rgb, depth)

    def nbytes(self) -> int:
        """Bytes held by keyframe pixels and poses."""
        per = sum(t.numel() * t.element_size() for t in self._rgb[:1] + self._depth[:1])
        return len(self.ids) * (per + 16 * 8)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """ids (K,), submaps (K,), poses (K, 4, 4), rgb (K, P, 3) uint8, depth (K, P), uv (P, 2)."""
        K = len(self.ids)
        P = self.uv.shape[0]
        return {
            "ids": np.asarray(self.ids, np.int64),
            "submaps": np.asarray(self.submaps, np.int64),
            "poses": np.stack(self._poses) if K else np.zeros((0, 4, 4)),
            "rgb": torch.stack(self._rgb).cpu().numpy() if K else np.zeros((0, P, 3), np.uint8),
            "depth": torch.stack(self._depth).cpu().numpy() if K else np.zeros((0, P), np.float32),
            "uv": self.uv.cpu().numpy(),
        }
