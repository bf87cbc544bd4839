"""What the map has seen: a set of voxels holding observed surface points.

A keyframe's new content is the fraction of its depth points that fall in
voxels no mapped keyframe has observed yet; it drives keyframe selection for
mapping, the iterations a keyframe gets, and which pixels of the current frame
the mapper samples more often.
"""

from __future__ import annotations

import numpy as np

from mcnd.types import Intrinsics


def voxel_keys(pts: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) world points (|p| < 100 km) -> (M,) int64 keys of their voxels of edge `voxel`."""
    q = np.floor(pts / voxel).astype(np.int64) + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def frame_points(depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, stride: int):
    """Pixels on a stride grid with valid depth -> (flat pixel index (M,), world points (M, 3))."""
    H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[::stride, ::stride].astype(np.float64)
    m = z > 0
    u, v, z = u[m], v[m], z[m]
    pc = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], -1)
    return v * W + u, pc @ c2w[:3, :3].T + c2w[:3, 3]


class Coverage:
    """Voxels (edge `voxel` metres) that mapped keyframes observed surface in."""

    def __init__(self, voxel: float):
        self.voxel = float(voxel)
        self._keys = np.zeros(0, np.int64)  # sorted, unique

    def __len__(self) -> int:
        return len(self._keys)

    def is_new(self, pts: np.ndarray) -> np.ndarray:
        """(M, 3) world points -> (M,) bool: in a voxel not observed yet."""
        if len(pts) == 0:
            return np.zeros(0, bool)
        return ~np.isin(voxel_keys(pts, self.voxel), self._keys, assume_unique=False)

    def add(self, pts: np.ndarray) -> None:
        """Mark the voxels of (M, 3) world points observed."""
        if len(pts):
            self._keys = np.union1d(self._keys, voxel_keys(pts, self.voxel))

    def state_dict(self) -> dict:
        return {"voxel": self.voxel, "keys": self._keys.copy()}

    def load_state_dict(self, s: dict) -> None:
        self.voxel, self._keys = float(s["voxel"]), np.asarray(s["keys"], np.int64).copy()

    def nbytes(self) -> int:
        return int(self._keys.nbytes)


def pixel_weights(
    shape: tuple[int, int], pix: np.ndarray, new: np.ndarray, stride: int, gain: float
) -> np.ndarray:
    """(H * W,) float32 sampling weights: 1, and 1 + gain on the stride x stride blocks of
    pixels whose sample `pix` (M,) flat indices showed new content `new` (M,) bool."""
    H, W = shape
    w = np.ones((H + stride, W + stride), np.float32)
    p = pix[new]
    for dy in range(stride):
        for dx in range(stride):
            w[p // W + dy, p % W + dx] = 1.0 + gain
    return np.ascontiguousarray(w[:H, :W]).reshape(-1)
