"""Keyframe database: downsampled pixels (RGB, depth) and the pose of each keyframe.

Memory is bounded by `max_keyframes`: past it, a random keyframe other than
the first and the newest is evicted. `nbytes()` reports what is held.

With `edge_pixels` E > 0 a keyframe also keeps up to E full-resolution pixels off the
grid where depth changes fast (`edge_pixels_of`: depth edges and grazing surfaces, the
thin parts that fall between the grid's pixels), and `sample` draws uniformly over a
keyframe's grid and edge pixels together. The grid alone is what `depth_image(s)`,
`slots_seeing` and `to_arrays` see.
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


def edge_pixels_of(depth: np.ndarray, fx: float, grad: float, stride: int, n: int) -> np.ndarray:
    """(m, 2) int (u, v) of at most n pixels off the stride grid (offset stride // 2) whose
    valid 3x3 neighbourhood spans more than `grad` pixel footprints (depth / fx) of depth
    per pixel: depth edges and surfaces seen at a grazing angle (grad 2.5: slopes over ~68
    degrees). The n steepest, ties in raster order; none at invalid (0) depth."""
    import cv2

    z = np.asarray(depth, np.float32)
    valid = z > 0
    z = cv2.medianBlur(z, 5)  # sensor noise (it grows as depth^2) would pass for slope
    valid &= z > 0
    big = np.float32(1e9)
    k = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(valid, z, -big), k)
    lo = cv2.erode(np.where(valid, z, big), k)
    score = np.where(valid, (hi - lo) * (fx / 2.0) / np.where(valid, z, 1.0), 0.0)
    o = stride // 2
    score[o::stride, o::stride] = 0.0  # the grid holds these already
    flat = score.ravel()
    cand = np.flatnonzero(flat > grad)
    if len(cand) > n:
        cand = np.sort(cand[np.argsort(-flat[cand], kind="stable")[:n]])
    W = z.shape[1]
    return np.stack([cand % W, cand // W], -1)


class KeyframeStore:
    """Keyframes of one agent: pixels on a stride grid (offset stride // 2), poses, submaps,
    and optionally up to `edge_pixels` full-resolution pixels at depth edges each."""

    def __init__(
        self,
        intr: Intrinsics,
        stride: int,
        max_keyframes: int,
        device: torch.device | str = "cpu",
        edge_pixels: int = 0,
        edge_grad: float = 2.5,
    ):
        self.intr, self.stride, self.max_keyframes = intr, int(stride), int(max_keyframes)
        self.edge_pixels, self.edge_grad = int(edge_pixels), float(edge_grad)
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
        P = self.uv.shape[0]
        # growing buffers (capacity doubles), rows in slot order
        self._rgb = torch.zeros(0, P, 3, dtype=torch.uint8, device=self.device)
        self._depth = torch.zeros(0, P, dtype=torch.float32, device=self.device)
        self._poses: list[np.ndarray] = []  # (4, 4) float64 c2w
        E = self.edge_pixels  # edge pixels: (u, v), rgb, depth, and how many of E are used
        self._e_uv = torch.zeros(0, E, 2, dtype=torch.int16, device=self.device)
        self._e_rgb = torch.zeros(0, E, 3, dtype=torch.uint8, device=self.device)
        self._e_depth = torch.zeros(0, E, dtype=torch.float32, device=self.device)
        self._e_n = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.evicted = 0
        self._rng = np.random.default_rng(0)

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, kf_id: int, frame: Frame, pose: np.ndarray, submap: int = 0) -> None:
        """Store frame's pixels on the stride grid and its (4, 4) c2w pose."""
        o, s = self.stride // 2, self.stride
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb[o::s, o::s])).reshape(-1, 3)
        dep = torch.from_numpy(np.ascontiguousarray(frame.depth[o::s, o::s], np.float32))
        n = len(self.ids)
        if n == self._rgb.shape[0]:
            cap = max(8, 2 * n)
            P = self.uv.shape[0]
            self._rgb = torch.cat([self._rgb, self._rgb.new_zeros(cap - n, P, 3)])
            self._depth = torch.cat([self._depth, self._depth.new_zeros(cap - n, P)])
            if self.edge_pixels:
                E = self.edge_pixels
                self._e_uv = torch.cat([self._e_uv, self._e_uv.new_zeros(cap - n, E, 2)])
                self._e_rgb = torch.cat([self._e_rgb, self._e_rgb.new_zeros(cap - n, E, 3)])
                self._e_depth = torch.cat([self._e_depth, self._e_depth.new_zeros(cap - n, E)])
                self._e_n = torch.cat([self._e_n, self._e_n.new_zeros(cap - n)])
        self._rgb[n] = rgb.to(self.device)
        self._depth[n] = dep.reshape(-1).to(self.device)
        if self.edge_pixels:
            e = edge_pixels_of(frame.depth, self.intr.fx, self.edge_grad, s, self.edge_pixels)
            m = len(e)
            self._e_n[n] = m
            self._e_uv[n, :m] = torch.from_numpy(e.astype(np.int16)).to(self.device)
            self._e_rgb[n, :m] = torch.from_numpy(frame.rgb[e[:, 1], e[:, 0]]).to(self.device)
            ez = np.asarray(frame.depth[e[:, 1], e[:, 0]], np.float32)
            self._e_depth[n, :m] = torch.from_numpy(ez).to(self.device)
        self.ids.append(int(kf_id))
        self.submaps.append(int(submap))
        self._poses.append(np.asarray(pose, np.float64).copy())
        if len(self.ids) > self.max_keyframes:
            victim = int(self._rng.integers(1, len(self.ids) - 1))
            for lst in (self.ids, self.submaps, self._poses):
                del lst[victim]
            keep = [i for i in range(n + 1) if i != victim]
            self._rgb[:n] = self._rgb[keep].clone()
            self._depth[:n] = self._depth[keep].clone()
            if self.edge_pixels:
                for name in ("_e_uv", "_e_rgb", "_e_depth", "_e_n"):
                    buf = getattr(self, name)
                    buf[:n] = buf[keep].clone()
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

    def depth_images(self) -> torch.Tensor:
        """(K, h, w) downsampled depth of every keyframe, slot order."""
        return self._depth[: len(self.ids)].view(len(self.ids), *self.grid_hw)

    def slots_of_submap(self, submap: int) -> list[int]:
        return [i for i, s in enumerate(self.submaps) if s == submap]

    def slots_seeing(
        self, boxes: list[tuple[np.ndarray, np.ndarray]], stride: int = 4
    ) -> list[int]:
        """Slots of the keyframes whose camera or depth (every `stride`-th stored pixel)
        lies inside any of the boxes, each given as (lo (3,), hi (3,)) world metres."""
        K = len(self.ids)
        if K == 0 or not boxes:
            return []
        i = self.intr
        uv = self.uv[::stride].double()
        d = self._depth[:K, ::stride].double()  # (K, P')
        ray = torch.stack(
            [(uv[:, 0] - i.cx) / i.fx, (uv[:, 1] - i.cy) / i.fy, torch.ones_like(uv[:, 0])], -1
        )
        T = torch.as_tensor(np.stack(self._poses), dtype=torch.float64, device=self.device)
        pts = torch.einsum("kij,kpj->kpi", T[:, :3, :3], d[..., None] * ray[None])
        pts = torch.cat([pts + T[:, None, :3, 3], T[:, None, :3, 3]], 1)  # + the camera
        valid = torch.cat([d > 0, torch.ones(K, 1, dtype=torch.bool, device=self.device)], 1)
        seen = torch.zeros(K, dtype=torch.bool, device=self.device)
        for lo, hi in boxes:
            lo_t = torch.as_tensor(lo, dtype=torch.float64, device=self.device)
            hi_t = torch.as_tensor(hi, dtype=torch.float64, device=self.device)
            inside = ((pts >= lo_t) & (pts <= hi_t)).all(-1) & valid
            seen |= inside.any(1)
        return seen.nonzero()[:, 0].tolist()

    def sample(self, n: int, slots: list[int], gen: torch.Generator) -> RaySample:
        """n pixels uniformly over the given keyframe slots (and within a keyframe uniformly
        over its grid and edge pixels)."""
        P = self.uv.shape[0]
        pick = torch.randint(0, len(slots), (n,), generator=gen)
        slot = torch.as_tensor(slots, dtype=torch.int64)[pick].to(self.device)
        if not self.edge_pixels:
            pix = torch.randint(0, P, (n,), generator=gen).to(self.device)
            rgb = self._rgb[slot, pix].float() / 255.0
            depth = self._depth[slot, pix]
            return RaySample(slot, self.uv[pix], rgb, depth)
        r = torch.rand(n, generator=gen, dtype=torch.float64).to(self.device)
        pix = (r * (P + self._e_n[slot])).long()
        edge = pix >= P
        g = torch.where(edge, 0, pix)
        e = torch.where(edge, pix - P, 0)
        uv = torch.where(edge[:, None], self._e_uv[slot, e].float(), self.uv[g])
        rgb = torch.where(edge[:, None], self._e_rgb[slot, e], self._rgb[slot, g]).float() / 255.0
        depth = torch.where(edge, self._e_depth[slot, e], self._depth[slot, g])
        return RaySample(slot, uv, rgb, depth)

    def edge_counts(self) -> list[int]:
        """Edge pixels held by each keyframe, slot order."""
        return self._e_n[: len(self.ids)].tolist() if self.edge_pixels else [0] * len(self.ids)

    def state_dict(self) -> dict:
        """Everything `add` and `sample` depend on, for a resume (load_state_dict)."""
        K = len(self.ids)
        return {
            "ids": list(self.ids),
            "submaps": list(self.submaps),
            "poses": [p.copy() for p in self._poses],
            "rgb": self._rgb[:K].cpu().clone(),
            "depth": self._depth[:K].cpu().clone(),
            "evicted": self.evicted,
            "rng": self._rng.bit_generator.state,
            "edge": None
            if not self.edge_pixels
            else {
                "uv": self._e_uv[:K].cpu().clone(),
                "rgb": self._e_rgb[:K].cpu().clone(),
                "depth": self._e_depth[:K].cpu().clone(),
                "n": self._e_n[:K].cpu().clone(),
            },
        }

    def load_state_dict(self, s: dict) -> None:
        """Continue from state_dict() of a store with the same intrinsics and stride."""
        if s["rgb"].shape[1:] != (self.uv.shape[0], 3):
            raise ValueError(f"keyframe pixels {tuple(s['rgb'].shape)} do not match this store")
        self.ids, self.submaps = list(s["ids"]), list(s["submaps"])
        self._poses = [np.asarray(p, np.float64).copy() for p in s["poses"]]
        self._rgb = s["rgb"].to(self.device).clone()
        self._depth = s["depth"].to(self.device).clone()
        self.evicted = int(s["evicted"])
        self._rng.bit_generator.state = s["rng"]
        e = s.get("edge")
        if self.edge_pixels:
            if e is None or e["uv"].shape[1] != self.edge_pixels:
                raise ValueError("keyframe edge pixels do not match this store's edge_pixels")
            self._e_uv, self._e_rgb = e["uv"].to(self.device), e["rgb"].to(self.device)
            self._e_depth, self._e_n = e["depth"].to(self.device), e["n"].to(self.device)
        elif e is not None:
            raise ValueError("the saved keyframes hold edge pixels; this store has edge_pixels=0")

    def nbytes(self) -> int:
        """Bytes held by keyframe pixels and poses."""
        return (
            self._rgb.numel() * self._rgb.element_size()
            + self._depth.numel() * self._depth.element_size()
            + len(self._poses) * 16 * 8
            + sum(
                t.numel() * t.element_size()
                for t in (self._e_uv, self._e_rgb, self._e_depth, self._e_n)
            )
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """ids (K,), submaps (K,), poses (K, 4, 4), rgb (K, P, 3) uint8, depth (K, P), uv (P, 2)."""
        K = len(self.ids)
        return {
            "ids": np.asarray(self.ids, np.int64),
            "submaps": np.asarray(self.submaps, np.int64),
            "poses": np.stack(self._poses) if K else np.zeros((0, 4, 4)),
            "rgb": self._rgb[:K].cpu().numpy(),
            "depth": self._depth[:K].cpu().numpy(),
            "uv": self.uv.cpu().numpy(),
        }
