"""Rigid registration of 3-D point sets: Kabsch, RANSAC on 3-D/3-D matches, ICP.

All transforms are (4, 4) float64 rigid motions ``T`` with ``dst ~ T @ src``
(points as rows: ``dst ~ src @ R.T + t``). Pure numpy (+ scipy's KD-tree);
no I/O, no network.

    T = kabsch(src, dst)                               # least squares, known matches
    r = ransac_rigid(src, dst, threshold_m=0.03, rng=np.random.default_rng(0))
    icp = icp_point_to_plane(src_cloud, dst_cloud, dst_normals, r.T, max_dist_m=0.05)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(N, 3), (N, 3) matched points (N >= 3), optional (N,) weights -> (4, 4) T, dst ~ T src.

    Weighted least-squares rotation and translation (Umeyama without scale);
    a reflection is turned into the nearest rotation.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / max(float(w.sum()), 1e-300)
    mu_s = w @ src
    mu_d = w @ dst
    H = (src - mu_s).T @ ((dst - mu_d) * w[:, None])  # (3, 3)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_d - R @ mu_s
    return T


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(4, 4) T, (N, 3) points -> (N, 3) T applied to them."""
    return np.asarray(pts, np.float64) @ T[:3, :3].T + T[:3, 3]


def rigid_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (degrees) of T_ref^-1 T_est."""
    E = np.linalg.inv(T_ref) @ T_est
    c = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.arccos(c)))


@dataclass
class RansacResult:
    """T (4, 4) dst ~ T src from the inliers; inliers (N,) bool; rmse_m over the inliers."""

    T: np.ndarray
    inliers: np.ndarray
    rmse_m: float
    iterations: int

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    threshold_m: float,
    rng: np.random.Generator,
    max_iters: int = 1000,
    confidence: float = 0.999,
    min_sample_dist_m: float = 0.05,
) -> RansacResult | None:
    """RANSAC over minimal 3-point samples of putative matches, then a least-squares re-fit.

    src, dst: (N, 3) matched points (match k: src[k] <-> dst[k]). A sample whose
    points are closer than min_sample_dist_m to each other, or whose pairwise
    distances differ between the two sides by more than 2 threshold_m (a rigid
    motion keeps distances), is skipped before any fit. The loop stops after
    max_iters or once the inlier ratio seen makes `confidence` certain; the
    winner is re-fitted on its inliers (twice, re-selecting inliers). None if
    fewer than 3 matches or no valid sample.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        return None
    best_mask, best_n, it = None, 0, 0
    needed = max_iters
    thr2 = threshold_m * threshold_m
    while it < min(max_iters, needed):
        it += 1
        idx = rng.choice(n, 3, replace=False)
        s, d = src[idx], dst[idx]
        ds = np.linalg.norm(s[[0, 0, 1]] - s[[1, 2, 2]], axis=1)
        dd = np.linalg.norm(d[[0, 0, 1]] - d[[1, 2, 2]], axis=1)
        if ds.min() < min_sample_dist_m or np.abs(ds - dd).max() > 2 * threshold_m:
            continue
        T = kabsch(s, d)
        r2 = ((transform(T, src) - dst) ** 2).sum(1)
        mask = r2 < thr2
        k = int(mask.sum())
        if k > best_n:
            best_n, best_mask = k, mask
            ratio = k / n
            p_fail = 1 - ratio**3
            needed = (
                it
                if p_fail <= 0
                else int(np.ceil(np.log(1 - confidence) / np.log(max(p_fail, 1e-12))))
            )
    if best_mask is None or best_n < 3:
        return None
    mask = best_mask
    T = kabsch(src[mask], dst[mask])
    for _ in range(2):
        r2 = ((transform(T, src) - dst) ** 2).sum(1)
        new = r2 < thr2
        if new.sum() < 3:
            break
        mask = new
        T = kabsch(src[mask], dst[mask])
    r2 = ((transform(T, src) - dst) ** 2).sum(1)
    rmse = float(np.sqrt(r2[mask].mean()))
    return RansacResult(T, mask, rmse, it)


@dataclass
class IcpResult:
    """T (4, 4) dst ~ T src; rmse_m: point-to-plane residual of the final correspondences;
    n_corr: correspondences within max_dist_m; fitness: n_corr / len(src)."""

    T: np.ndarray
    rmse_m: float
    n_corr: int
    fitness: float
    iterations: int


def icp_point_to_plane(
    src: np.ndarray,
    dst: np.ndarray,
    dst_normals: np.ndarray,
    T0: np.ndarray,
    max_dist_m: float,
    iters: int = 20,
    tol: float = 1e-6,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    anchor_weight: float = 1.0,
) -> IcpResult:
    """Point-to-plane ICP from T0: src (N, 3), dst (M, 3) with unit normals (M, 3).

    Each iteration pairs every transformed src point with its nearest dst point
    (KD-tree) within max_dist_m and solves the linearised point-to-plane least
    squares (6 unknowns, small-angle rotation, then re-orthonormalised), with
    Huber weights at max_dist_m / 3. Stops when the update is below tol.
    anchors: optional known matches (src_pts (A, 3), dst_pts (A, 3)), e.g.
    RANSAC inliers, added as point-to-point rows weighted by anchor_weight;
    they keep a planar overlap from sliding along its planes.
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    nrm = np.asarray(dst_normals, np.float64)
    tree = cKDTree(dst)
    T = np.asarray(T0, np.float64).copy()
    done = 0
    delta = max_dist_m / 3
    for _ in range(iters):
        done += 1
        p = transform(T, src)
        dist, j = tree.query(p, distance_upper_bound=max_dist_m)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], dst[j[ok]], nrm[j[ok]]
        r = ((p - q) * n).sum(1)  # (K,) signed distances to the planes
        A = np.concatenate([np.cross(p, n), n], axis=1)  # (K, 6): d r / d [w, t]
        w = np.where(np.abs(r) <= delta, 1.0, delta / np.maximum(np.abs(r), 1e-12))
        H = A.T @ (A * w[:, None]) + 1e-9 * np.eye(6)
        g = A.T @ (w * r)
        if anchors is not None and len(anchors[0]):
            pa = transform(T, anchors[0])
            ra = (pa - anchors[1]).reshape(-1)  # (3A,)
            Ja = np.zeros((len(pa), 3, 6))  # d (R p + t) / d [w, t] = [-[p]x, I]
            Ja[:, 0, 1], Ja[:, 0, 2] = pa[:, 2], -pa[:, 1]
            Ja[:, 1, 0], Ja[:, 1, 2] = -pa[:, 2], pa[:, 0]
            Ja[:, 2, 0], Ja[:, 2, 1] = pa[:, 1], -pa[:, 0]
            Ja[:, :, 3:] = np.eye(3)
            Ja = Ja.reshape(-1, 6)
            H += anchor_weight * Ja.T @ Ja
            g += anchor_weight * Ja.T @ ra
        x = -np.linalg.solve(H, g)
        dT = _exp_small(x)
        T = dT @ T
        if np.linalg.norm(x) < tol:
            break
    p = transform(T, src)
    dist, j = tree.query(p, distance_upper_bound=max_dist_m)
    ok = np.isfinite(dist)
    n_corr = int(ok.sum())
    rmse = (
        float(np.sqrt((((p[ok] - dst[j[ok]]) * nrm[j[ok]]).sum(1) ** 2).mean())) if n_corr else 0.0
    )
    return IcpResult(T, rmse, n_corr, n_corr / max(len(src), 1), done)


def _exp_small(x: np.ndarray) -> np.ndarray:
    """(6,) [w, t] -> (4, 4) rigid motion: rotation by Rodrigues of w, translation t."""
    w, t = x[:3], x[3:]
    th = float(np.linalg.norm(w))
    Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        R = np.eye(3) + Kx
    else:
        R = np.eye(3) + np.sin(th) / th * Kx + (1 - np.cos(th)) / th**2 * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
