"""The overlap region of a registered pair, in the global frame.

The paper takes "overlapping region boundaries from the depth input"; no
image crosses the network here, so each agent decides from what it has:
its own keyframes' depth (the surfaces it observed) and the peer's keyframe
poses (exchanged) with the peer camera's depth range. A surface voxel of
the own map is in the overlap when at least one peer keyframe's frustum
holds it within that depth range: both agents observed it (up to
occlusion, which a frustum test cannot see; the distillation weights each
point by how well the two fields already agree, so a voxel the peer never
truly saw is pulled little).

Shapes: points (N, 3) float; poses (M, 4, 4) camera-to-world; K (3, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def backproject_depths(
    depths: np.ndarray, c2w: np.ndarray, K: np.ndarray, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """depths (M, h, w) metres, 0 = invalid; c2w (M, 4, 4); K (3, 3) of that (h, w).

    Returns points (P, 3) in the poses' frame and the index (P,) of the depth
    image each came from."""
    M, h, w = depths.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    u, v = u.reshape(-1).astype(np.float64), v.reshape(-1).astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    pts, idx = [], []
    for m in range(M):
        d = depths[m, ::stride, ::stride].reshape(-1).astype(np.float64)
        ok = d > 0
        p = rays[ok] * d[ok, None]
        pts.append(p @ c2w[m, :3, :3].T + c2w[m, :3, 3])
        idx.append(np.full(len(p), m, np.int64))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(idx)


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) -> (V, 3) int64 unique voxel indices of the points."""
    if not len(points):
        return np.zeros((0, 3), np.int64)
    return np.unique(np.floor(points / voxel_m).astype(np.int64), axis=0)


def in_frusta(
    points: np.ndarray,
    c2w: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    near_m: float,
    far_m: float | np.ndarray,
) -> np.ndarray:
    """(N,) int: how many of the cameras c2w (M, 4, 4) hold each point in their image and
    within [near_m, far_m] (one far for all, or (M,) one per camera)."""
    count = np.zeros(len(points), np.int64)
    far = np.broadcast_to(np.asarray(far_m, np.float64), (len(c2w),))
    for m in range(len(c2w)):
        w2c = np.linalg.inv(c2w[m])
        q = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = q[:, 2]
        ok = (z > near_m) & (z < far[m])
        zs = np.where(ok, z, 1.0)
        u = K[0, 0] * q[:, 0] / zs + K[0, 2]
        v = K[1, 1] * q[:, 1] / zs + K[1, 2]
        ok &= (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        count += ok
    return count


@dataclass
class OverlapRegion:
    """Surface voxels both agents observed, global frame.

    centres (V, 3) metres; voxel_m; own_kfs / peer_kfs: keyframe ids of each side
    that see some of the region (the distillation renders rays of own_kfs)."""

    centres: np.ndarray
    voxel_m: float
    own_kfs: list[int]
    peer_kfs: list[int]

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def volume_m3(self) -> float:
        return len(self.centres) * self.voxel_m**3

    def sample(self, n: int, rng: np.random.Generator, band_m: float = 0.0) -> np.ndarray:
        """(n, 3) points uniform in random region voxels, grown by band_m on every side."""
        if not len(self.centres):
            return np.zeros((0, 3))
        i = rng.integers(0, len(self.centres), n)
        half = self.voxel_m / 2 + band_m
        return self.centres[i] + rng.uniform(-half, half, (n, 3))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's voxel is in the region."""
        if not len(self.centres):
            return np.zeros(len(points), bool)
        keys = {tuple(k) for k in np.floor(self.centres / self.voxel_m).astype(np.int64)}
        pk = np.floor(points / self.voxel_m).astype(np.int64)
        return np.fromiter((tuple(k) in keys for k in pk), bool, len(pk))


def overlap_region(
    own_points: np.ndarray,
    own_point_kf: np.ndarray,
    own_kf_ids: list[int],
    peer_c2w: np.ndarray,
    peer_kf_ids: list[int],
    K: np.ndarray,
    width: int,
    height: int,
    near_m: float,
    far_m: float | np.ndarray,
    voxel_m: float = 0.1,
    min_views: int = 1,
) -> OverlapRegion:
    """The overlap of a pair, from the own observed surface and the peer's cameras.

    own_points (P, 3): the own keyframes' back-projected depth, global frame, with
    own_point_kf (P,) the index into own_kf_ids of the keyframe each came from;
    peer_c2w (M, 4, 4): the peer's keyframe poses in the global frame (ids peer_kf_ids),
    camera K / width / height and depth range [near_m, far_m] of the peer's sensor.
    A voxel is in the region when >= min_views peer keyframes hold its centre."""
    if not len(own_points) or not len(peer_c2w):
        return OverlapRegion(np.zeros((0, 3)), voxel_m, [], [])
    keys, inv = np.unique(
        np.floor(own_points / voxel_m).astype(np.int64), axis=0, return_inverse=True
    )
    centres = (keys + 0.5) * voxel_m
    seen = in_frusta(centres, peer_c2w, K, width, height, near_m, far_m) >= min_views
    own_kfs = sorted({own_kf_ids[i] for i in np.unique(own_point_kf[seen[inv.reshape(-1)]])})
    peer_kfs = [
        peer_kf_ids[m]
        for m in range(len(peer_c2w))
        if in_frusta(centres[seen], peer_c2w[m : m + 1], K, width, height, near_m, far_m).any()
    ]
    return OverlapRegion(centres[seen], voxel_m, own_kfs, peer_kfs)
