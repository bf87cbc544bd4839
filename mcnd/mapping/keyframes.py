"""Keyframe database: downsampled pixels (RGB, depth) and the pose of each keyframe.

Memory is bounded by `max_keyframes`: past it, a random keyframe other than
the first and the newest is evicted. `nbytes()` reports what is held. On the CPU the
pixel buffers are reserved once for max_keyframes + 1 rows (torch.empty: untouched
pages are not resident), so a keyframe costs its own bytes and no copy of the store.

With `sample_stride` s < stride S the store keeps the pixels of a denser grid (stride s,
offset (S // 2) % s, of which the stride-S grid is a subset) and `sample` draws training
rays from all of them; everything else (`uv`, `grid_hw`, `depth_image(s)`, `slots_seeing`,
`to_arrays`: the keyframe depth that culls meshes, finds overlaps, seeds views and goes
into checkpoints) sees the stride-S grid, as without it. It trains on 4x the distinct
pixels at s = S / 2 for 4x the keyframe pixel memory, and no other cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcnd.types import Frame, Intrinsics

SEEN_BOXES = 64  # boxes whose slots_seeing answers are kept (a submap's box changes as it grows)


@dataclass
class RaySample:
    """Sampled keyframe pixels: slot (R,) into the store, uv (R, 2) full-res pixel coords,
    rgb (R, 3) in [0, 1], depth (R,) metres (0 invalid)."""

    slot: torch.Tensor
    uv: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor


def _grid(intr: Intrinsics, offset: int, stride: int) -> tuple[tuple[int, int], torch.Tensor]:
    """(h, w) and (h * w, 2) float32 (u, v) of the pixel grid offset + k * stride."""
    vs = np.arange(offset, intr.height, stride)
    us = np.arange(offset, intr.width, stride)
    v, u = np.meshgrid(vs, us, indexing="ij")
    uv = torch.tensor(np.stack([u.ravel(), v.ravel()], -1), dtype=torch.float32)
    return (len(vs), len(us)), uv


# the most address space the CPU store reserves at once (above: it grows by doubling)
RESERVE_MAX_BYTES = 1 << 30


class KeyframeStore:
    """Keyframes of one agent: pixels on a stride grid (offset stride // 2), poses, submaps;
    optionally the pixels of a denser grid (sample_stride) that training rays draw from."""

    def __init__(
        self,
        intr: Intrinsics,
        stride: int,
        max_keyframes: int,
        device: torch.device | str = "cpu",
        sample_stride: int = 0,
    ):
        self.intr, self.stride, self.max_keyframes = intr, int(stride), int(max_keyframes)
        self.device = torch.device(device)
        S = self.stride
        s = int(sample_stride) or S
        if s < 1 or s > S or S % s:
            raise ValueError(f"sample stride {s} must divide the keyframe stride {S}")
        self.sample_stride = s
        self._so = S // 2 if s == S else (S // 2) % s  # the sample grid's offset
        self.grid_hw, self.uv = _grid(intr, S // 2, S)
        self.uv = self.uv.to(self.device)
        self._sgrid_hw, self._suv = _grid(intr, self._so, s)
        self._suv = self._suv.to(self.device)
        # the stride-S grid inside the sample grid: rows/cols start::step
        self._sub = ((S // 2 - self._so) // s, S // s)
        self.ids: list[int] = []
        self.submaps: list[int] = []
        P = self._suv.shape[0]
        # rows in slot order, the first len(ids) in use (see _reserve)
        self._rgb = torch.empty(0, P, 3, dtype=torch.uint8, device=self.device)
        self._depth = torch.empty(0, P, dtype=torch.float32, device=self.device)
        # (4, 4) float64 c2w of the slots, rows written in place (_reserve_poses): one
        # buffer, not a small array a keyframe re-made at each pose update (issue #11)
        self._poses = np.zeros((0, 4, 4))
        self.evicted = 0
        self._rng = np.random.default_rng(0)
        # slots_seeing's answers: box (lo, hi bytes) -> {kf_id: seen}; a keyframe's entries
        # go when its pose changes or it is evicted, the oldest box's past SEEN_BOXES boxes
        self._seen: dict[bytes, dict[int, bool]] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, kf_id: int, frame: Frame, pose: np.ndarray, submap: int = 0) -> None:
        """Store frame's pixels on the stride grid and its (4, 4) c2w pose."""
        o, s = self._so, self.sample_stride
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb[o::s, o::s])).reshape(-1, 3)
        dep = torch.from_numpy(np.ascontiguousarray(frame.depth[o::s, o::s], np.float32))
        n = len(self.ids)
        self._reserve(n + 1)
        self._rgb[n] = rgb.to(self.device)
        self._depth[n] = dep.reshape(-1).to(self.device)
        self.ids.append(int(kf_id))
        self.submaps.append(int(submap))
        self._reserve_poses(n + 1)
        self._poses[n] = np.asarray(pose, np.float64)
        if len(self.ids) > self.max_keyframes:
            victim = int(self._rng.integers(1, len(self.ids) - 1))
            gone = self.ids[victim]
            for lst in (self.ids, self.submaps):
                del lst[victim]
            self._poses[victim:n] = self._poses[victim + 1 : n + 1].copy()
            # the rows after it move up one (in place: the same rows as gathering all but
            # it, one copy of only those rows: ~60 ms less a keyframe at 2000 320x240 ones)
            self._rgb[victim:n] = self._rgb[victim + 1 : n + 1].clone()
            self._depth[victim:n] = self._depth[victim + 1 : n + 1].clone()
            self.evicted += 1
            self._forget(gone)

    def _reserve(self, rows: int) -> None:
        """Room for `rows` keyframes. On the CPU the buffers are made once for
        max_keyframes + 1 rows with torch.empty: a page is resident only once a keyframe
        is written into it, so the RSS grows by the keyframes' bytes and never holds an
        unused or a freed old copy (growing by torch.cat to a doubled capacity of zeros
        held up to 2x the keyframes' bytes, and freed each old copy into the heap). On an
        accelerator, whose memory is committed when allocated, the capacity doubles
        (capped at max_keyframes + 1), as it does on the CPU past RESERVE_MAX_BYTES."""
        cap = self._rgb.shape[0]
        if rows <= cap:
            return
        full = self.max_keyframes + 1
        P = self._suv.shape[0]
        once = self.device.type == "cpu" and full * P * 7 <= RESERVE_MAX_BYTES
        new = full if once else min(full, max(8, 2 * cap, rows))
        new = max(new, rows)
        n = min(len(self.ids), cap)  # the rows held (load_state_dict: none yet)
        rgb = torch.empty(new, P, 3, dtype=torch.uint8, device=self.device)
        dep = torch.empty(new, P, dtype=torch.float32, device=self.device)
        rgb[:n], dep[:n] = self._rgb[:n], self._depth[:n]
        self._rgb, self._depth = rgb, dep

    def _reserve_poses(self, rows: int) -> None:
        """Room for `rows` poses (the capacity doubles; the rows in use are copied)."""
        cap = self._poses.shape[0]
        if rows <= cap:
            return
        new = np.zeros((max(rows, 8, 2 * cap), 4, 4))
        n = min(len(self.ids), cap)
        new[:n] = self._poses[:n]
        self._poses = new

    def slot_of(self, kf_id: int) -> int | None:
        try:
            return self.ids.index(int(kf_id))
        except ValueError:
            return None

    def pose(self, slot: int) -> np.ndarray:
        """(4, 4) c2w of the slot (a copy: set_pose writes the row in place)."""
        if not -len(self.ids) <= slot < len(self.ids):
            raise IndexError(f"slot {slot} of {len(self.ids)}")
        return self._poses[slot % len(self.ids)].copy()

    def set_pose(self, kf_id: int, pose: np.ndarray) -> bool:
        """Replace a keyframe's pose; False when it is not (or no longer) held."""
        slot = self.slot_of(kf_id)
        if slot is None:
            return False
        pose = np.asarray(pose, np.float64)
        if not np.array_equal(pose, self._poses[slot]):
            self._poses[slot] = pose
            self._forget(int(kf_id))
        return True

    def _forget(self, kf_id: int) -> None:
        for d in self._seen.values():
            d.pop(kf_id, None)

    def poses(self) -> dict[int, np.ndarray]:
        return {k: self._poses[i].copy() for i, k in enumerate(self.ids)}

    def poses_tensor(self, dtype=torch.float32) -> torch.Tensor:
        """(K, 4, 4) c2w poses in slot order."""
        K = len(self.ids)
        return torch.tensor(self._poses[:K], dtype=dtype, device=self.device)

    def _on_grid(self, x: torch.Tensor) -> torch.Tensor:
        """(K, P_sample, ...) rows -> (K, h, w, ...) on the stride grid."""
        x = x.view(x.shape[0], *self._sgrid_hw, *x.shape[2:])
        if self.sample_stride == self.stride:
            return x
        a, st = self._sub
        return x[:, a::st, a::st].contiguous()

    def depth_image(self, slot: int) -> torch.Tensor:
        """(h, w) downsampled depth of one keyframe."""
        return self._on_grid(self._depth[slot : slot + 1])[0]

    def depth_images(self) -> torch.Tensor:
        """(K, h, w) downsampled depth of every keyframe, slot order."""
        return self._on_grid(self._depth[: len(self.ids)])

    def slots_of_submap(self, submap: int) -> list[int]:
        return [i for i, s in enumerate(self.submaps) if s == submap]

    def slots_seeing(
        self, boxes: list[tuple[np.ndarray, np.ndarray]], stride: int = 4
    ) -> list[int]:
        """Slots of the keyframes whose camera or depth (every `stride`-th stored pixel)
        lies inside any of the boxes, each given as (lo (3,), hi (3,)) world metres.

        A keyframe's answer for a box is kept until its pose changes (set_pose) or it is
        evicted, so a call tests only the keyframes (and boxes) not seen before: the same
        answers as testing all, at a cost that follows the new keyframes, not the store."""
        K = len(self.ids)
        if K == 0 or not boxes:
            return []
        keys = [
            np.asarray(lo, np.float64).tobytes()
            + np.asarray(hi, np.float64).tobytes()
            + bytes([stride])
            for lo, hi in boxes
        ]
        for k in keys:
            if k not in self._seen:
                self._seen[k] = {}
            else:  # most recently used last
                self._seen[k] = self._seen.pop(k)
        while len(self._seen) > SEEN_BOXES:
            del self._seen[next(iter(self._seen))]
        todo = sorted({i for k in keys for i, f in enumerate(self.ids) if f not in self._seen[k]})
        if todo:
            inside = self._inside(todo, boxes, stride)  # (len(todo), len(boxes))
            for j, k in enumerate(keys):
                d = self._seen[k]
                for r, i in enumerate(todo):
                    d[self.ids[i]] = bool(inside[r, j])
        return [i for i, f in enumerate(self.ids) if any(self._seen[k][f] for k in keys)]

    def _inside(self, slots: list[int], boxes, stride: int) -> np.ndarray:
        """(len(slots), len(boxes)) bool: the slot's camera or a depth point in the box."""
        i = self.intr
        uv = self.uv[::stride].double()
        sl = torch.as_tensor(slots, dtype=torch.int64)
        d = self.depth_images()[sl].reshape(len(slots), -1)[:, ::stride].double()  # (K, P')
        ray = torch.stack(
            [(uv[:, 0] - i.cx) / i.fx, (uv[:, 1] - i.cy) / i.fy, torch.ones_like(uv[:, 0])], -1
        )
        T = torch.as_tensor(
            self._poses[np.asarray(slots, np.int64)], dtype=torch.float64, device=self.device
        )
        pts = torch.einsum("kij,kpj->kpi", T[:, :3, :3], d[..., None] * ray[None])
        pts = torch.cat([pts + T[:, None, :3, 3], T[:, None, :3, 3]], 1)  # + the camera
        K = len(slots)
        valid = torch.cat([d > 0, torch.ones(K, 1, dtype=torch.bool, device=self.device)], 1)
        out = np.zeros((K, len(boxes)), bool)
        for j, (lo, hi) in enumerate(boxes):
            lo_t = torch.as_tensor(lo, dtype=torch.float64, device=self.device)
            hi_t = torch.as_tensor(hi, dtype=torch.float64, device=self.device)
            inside = ((pts >= lo_t) & (pts <= hi_t)).all(-1) & valid
            out[:, j] = inside.any(1).cpu().numpy()
        return out

    def sample(self, n: int, slots: list[int], gen: torch.Generator) -> RaySample:
        """n pixels uniformly over the given keyframe slots (on the sample grid)."""
        P = self._suv.shape[0]
        pick = torch.randint(0, len(slots), (n,), generator=gen)
        slot = torch.as_tensor(slots, dtype=torch.int64)[pick].to(self.device)
        pix = torch.randint(0, P, (n,), generator=gen).to(self.device)
        rgb = self._rgb[slot, pix].float() / 255.0
        depth = self._depth[slot, pix]
        return RaySample(slot, self._suv[pix], rgb, depth)

    def pixels(self, slot: torch.Tensor, pix: torch.Tensor) -> RaySample:
        """The given (slot, sample-grid pixel) pairs, as `sample` returns them."""
        slot, pix = slot.to(self.device), pix.to(self.device)
        rgb = self._rgb[slot, pix].float() / 255.0
        return RaySample(slot, self._suv[pix], rgb, self._depth[slot, pix])

    def sample_pixels(self) -> tuple[torch.Tensor, torch.Tensor]:
        """uv (P, 2) of the sample grid and depth (K, P) of every keyframe on it."""
        return self._suv, self._depth[: len(self.ids)]

    def sample_grid_pixels(self, step: int) -> torch.Tensor:
        """Indices into the sample grid's P pixels of every step-th row and column."""
        h, w = self._sgrid_hw
        return torch.arange(h * w, device=self.device).view(h, w)[::step, ::step].reshape(-1)

    def state_dict(self) -> dict:
        """Everything `add` and `sample` depend on, for a resume (load_state_dict)."""
        K = len(self.ids)
        return {
            "ids": list(self.ids),
            "submaps": list(self.submaps),
            "poses": [p.copy() for p in self._poses[:K]],
            "rgb": self._rgb[:K].cpu().clone(),
            "depth": self._depth[:K].cpu().clone(),
            "evicted": self.evicted,
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, s: dict) -> None:
        """Continue from state_dict() of a store with the same intrinsics and stride."""
        if s["rgb"].shape[1:] != (self._suv.shape[0], 3):
            raise ValueError(f"keyframe pixels {tuple(s['rgb'].shape)} do not match this store")
        self.ids, self.submaps = list(s["ids"]), list(s["submaps"])
        poses = [np.asarray(p, np.float64) for p in s["poses"]]
        if len(poses) != len(self.ids):
            raise ValueError(f"{len(poses)} keyframe poses for {len(self.ids)} keyframes")
        self._poses = np.zeros((0, 4, 4))
        self._reserve_poses(len(poses))
        for i, p in enumerate(poses):
            self._poses[i] = p
        P = self._suv.shape[0]
        self._rgb = torch.empty(0, P, 3, dtype=torch.uint8, device=self.device)
        self._depth = torch.empty(0, P, dtype=torch.float32, device=self.device)
        self._reserve(len(self.ids))
        K = len(self.ids)
        self._rgb[:K] = s["rgb"].to(self.device)
        self._depth[:K] = s["depth"].to(self.device)
        self.evicted = int(s["evicted"])
        self._rng.bit_generator.state = s["rng"]
        self._seen = {}

    def nbytes(self) -> int:
        """Bytes of the keyframes' pixels and poses (the rows in use: on the CPU the
        reserved rows beyond them are not resident, see _reserve)."""
        K, P = len(self.ids), self._suv.shape[0]
        return K * P * (3 * self._rgb.element_size() + self._depth.element_size()) + K * 16 * 8

    def reserved_bytes(self) -> int:
        """Bytes of the pixel buffers as allocated (address space on the CPU)."""
        return self._rgb.numel() * self._rgb.element_size() + (
            self._depth.numel() * self._depth.element_size()
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """ids (K,), submaps (K,), poses (K, 4, 4), rgb (K, P, 3) uint8, depth (K, P), uv (P, 2)."""
        K = len(self.ids)
        return {
            "ids": np.asarray(self.ids, np.int64),
            "submaps": np.asarray(self.submaps, np.int64),
            "poses": self._poses[:K].copy(),
            "rgb": self._on_grid(self._rgb[:K]).reshape(K, -1, 3).cpu().numpy(),
            "depth": self._on_grid(self._depth[:K]).reshape(K, -1).cpu().numpy(),
            "uv": self.uv.cpu().numpy(),
        }
