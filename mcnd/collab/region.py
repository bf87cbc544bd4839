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
import torch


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
    depth: DepthViews | None = None,
    chunk: int = 4096,
) -> np.ndarray:
    """(N,) int: how many of the cameras c2w (M, 4, 4) hold each point in their image and
    within [near_m, far_m] (one far for all, or (M,) one per camera); with `depth`, the
    depth those cameras observed, only those that saw the point: valid depth at its pixel
    and the point no farther than that depth + depth.behind_m (not occluded).

    All cameras at once on `chunk` points at a time, in float32 (a camera-by-camera
    float64 loop was 64 % of a 300-frame global mesh's CPU time)."""
    N, M = len(points), len(c2w)
    count = np.zeros(N, np.int64)
    if N == 0 or M == 0:
        return count
    w2c = torch.from_numpy(np.linalg.inv(np.asarray(c2w, np.float64))).float()
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    far = torch.from_numpy(np.broadcast_to(np.asarray(far_m, np.float64), (M,)).copy()).float()
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    if depth is not None:
        dimg = torch.from_numpy(np.ascontiguousarray(depth.depth, np.float32)).reshape(M, -1)
        h, w = depth.depth.shape[1:]
    for s in range(0, N, chunk):
        p = torch.from_numpy(np.asarray(points[s : s + chunk], np.float32))
        q = torch.einsum("mij,nj->mni", R, p) + t[:, None]  # (M, C, 3)
        z = q[..., 2]
        ok = (z > near_m) & (z < far[:, None])
        zs = torch.where(ok, z, torch.ones_like(z))
        u = fx * q[..., 0] / zs + cx
        v = fy * q[..., 1] / zs + cy
        ok &= (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        if depth is not None:
            j = torch.round((u - depth.offset) / depth.stride).long().clamp(0, w - 1)
            i = torch.round((v - depth.offset) / depth.stride).long().clamp(0, h - 1)
            d = torch.gather(dimg, 1, i * w + j)  # (M, C)
            ok &= (d > 0) & (z <= d + depth.behind_m)
        count[s : s + len(p)] = ok.sum(0).numpy()
    return count


@dataclass
class DepthViews:
    """What cameras observed: depth (M, h, w) metres (0: none) on a pixel grid whose
    (i, j) is full-resolution pixel (offset + j * stride, offset + i * stride)."""

    depth: np.ndarray
    stride: int
    offset: int
    behind_m: float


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


def _fine_cells(
    centres: np.ndarray, half_m: float, lo: np.ndarray, ext: np.ndarray, res: int
) -> np.ndarray:
    """(C, 3) int64 unique cells of a res^3 grid over the box [lo, lo + ext] that meet the
    cubes of half-side half_m around centres (V, 3)."""
    i0 = np.floor((centres - half_m - lo) / ext * res).astype(np.int64)
    i1 = np.floor((centres + half_m - lo) / ext * res).astype(np.int64)
    i0, i1 = np.clip(i0, 0, res - 1), np.clip(i1, 0, res - 1)
    inside = np.all(centres + half_m >= lo, 1) & np.all(centres - half_m <= lo + ext, 1)
    i0, i1 = i0[inside], i1[inside]
    if not len(i0):
        return np.zeros((0, 3), np.int64)
    n = (i1 - i0 + 1).max(0)
    off = np.stack(np.meshgrid(*(np.arange(k) for k in n), indexing="ij"), -1).reshape(-1, 3)
    bitmap = np.zeros(res**3, bool) if res**3 <= 1 << 26 else None  # else: sort
    keys = []
    for s in range(0, len(i0), 256):  # bounded memory: 256 voxels at a time
        c = i0[s : s + 256, None, :] + off[None]
        c = c[np.all(c <= i1[s : s + 256, None, :], -1)]
        key = c[:, 0] + res * (c[:, 1] + res * c[:, 2])
        if bitmap is not None:
            bitmap[key] = True
        else:
            keys.append(np.unique(key))
    k = np.flatnonzero(bitmap) if bitmap is not None else np.unique(np.concatenate(keys))
    return np.stack([k % res, (k // res) % res, k // (res * res)], -1)


def field_rows(chain, centres: np.ndarray, voxel_m: float, band_m: float = 0.05) -> dict:
    """The parameter rows of a SubmapChain that carry a region, as `chain.state()` names.

    centres (V, 3): the region's voxel centres in the chain's frame, voxel_m their size,
    band_m the margin the distillation samples around them. Returns name -> (n_rows,)
    bool over the tensor viewed as rows of its last axis (protocol/deltas.py): for each
    hash table (L, T, F) the entries (l, t) that any point of the region interpolates
    (the 8 corners, at every level, of every finest-level cell meeting the region: the
    same index the encoding computes); for each tri-plane (1, C, H, W) the rows (c, h)
    whose H coordinate the region spans. Other tensors (decoders, boxes) are not spatial
    and not named."""
    import torch

    from mcnd.field.hashgrid import _fused_index_weights

    half = voxel_m / 2 + band_m
    out: dict[str, np.ndarray] = {}
    for k, (box, f) in enumerate(zip(chain.boxes, chain.fields, strict=True)):
        lo, ext = np.asarray(box.lo, np.float64), np.asarray(box.extent, np.float64)
        grids = {n: g for n, g in (("grid_geo", f.grid_geo), ("grid_col", f.grid_col)) if g}
        res = max([int(g.res[-1]) for g in grids.values()] + [64])
        cells = _fine_cells(np.asarray(centres, np.float64), half, lo, ext, res)
        xn = torch.as_tensor((cells + 0.5) / res * 2 - 1, dtype=torch.float32)
        for name, g in grids.items():
            L, T, _ = g.table.shape
            mask = np.zeros(L * T, bool)
            for x in xn.split(32768):
                idx = _fused_index_weights(x, g.res.cpu(), T, g.dense.cpu())[0]
                mask[idx.reshape(-1).numpy()] = True
            out[f"submap{k}.{name}.table"] = mask
        for name, tp in (("tri_geo", f.tri_geo), ("tri_col", f.tri_col)):
            if tp is None:
                continue
            for plane, b in (("xy", 1), ("xz", 2), ("yz", 2)):
                _, C, H, _ = getattr(tp, plane).shape
                h = (xn[:, b].numpy().astype(np.float64) + 1) / 2 * (H - 1)
                spanned = np.zeros(H, bool)
                for r in (np.floor(h), np.ceil(h)):
                    spanned[np.clip(r.astype(np.int64), 0, H - 1)] = True
                mask = np.broadcast_to(spanned, (C, H)).copy()
                out[f"submap{k}.{name}.{plane}"] = mask.reshape(-1)
    return out
