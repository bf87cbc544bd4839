"""Failure detection and recovery for the tracker: pure functions and small types.

- `MotionModel`: constant-velocity prediction fed only by frames tracked "ok"
  (a weak frame moves the base pose but not the velocity; a lost frame changes
  nothing and breaks the velocity chain).
- `step_within_bound`: a pose change against a physical speed bound (m/s,
  deg/s) over the time between the two frames.
- `depth_agreement`: how well a keyframe's depth, warped into the current
  frame by a candidate pose, agrees with the current depth.
- `rgbd_odometry`: Open3D's RGB-D odometry (hybrid photometric + geometric
  term, coarse to fine), the second estimator on the same frame.
- `orb_features`, `match_rigid`: ORB keypoints lifted to 3-D by their depth,
  matched and registered by RANSAC (Kabsch on 3-D/3-D), for relocalisation
  against earlier keyframes when tracking is lost.
- `interpolate_pose`: poses of a lost stretch, between its two ends.

Poses are w2c (4, 4) float64 ("G") unless said otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mcnd.geometry.se3 import exp_np, log_np, rotation_angle_deg

STATES = ("ok", "weak", "lost")


# --------------------------------------------------------------------------- motion


@dataclass
class MotionModel:
    """base: (4, 4) last accepted w2c pose and its timestamp; velocity: (4, 4)
    G_t G_{t-1}^-1 per frame, measured only between two consecutive ok frames (None
    until then). Weak frames move the base but never the velocity; lost frames change
    nothing, so a failure is never extrapolated."""

    base: np.ndarray
    stamp: float
    velocity: np.ndarray | None = None
    base_ok: bool = True  # the base pose came from an ok frame just before

    def predict(self) -> np.ndarray:
        """w2c prediction for the next frame (an initial guess, never accepted as is)."""
        if self.velocity is None:
            return self.base
        return self.velocity @ self.base

    def update(self, G: np.ndarray, stamp: float, state: str) -> None:
        """Feed the outcome of one frame (its w2c pose G and state)."""
        if state == "ok":
            if self.base_ok:
                self.velocity = G @ np.linalg.inv(self.base)
            self.base, self.stamp, self.base_ok = G, stamp, True
        elif state == "weak":
            self.base, self.stamp, self.base_ok = G, stamp, False
        elif state == "lost":
            self.base_ok = False
        else:
            raise ValueError(f"unknown tracking state {state!r}")


def pose_step(Ga: np.ndarray, Gb: np.ndarray) -> tuple[float, float]:
    """Camera motion between two w2c poses: (translation m, rotation deg)."""
    rel = Gb @ np.linalg.inv(Ga)  # maps camera a to camera b coordinates
    # camera centre c = -R^T t; the distance between the centres is |rel's translation|
    # only up to rotation, so use the centres themselves
    ca = -Ga[:3, :3].T @ Ga[:3, 3]
    cb = -Gb[:3, :3].T @ Gb[:3, 3]
    return float(np.linalg.norm(cb - ca)), rotation_angle_deg(rel[:3, :3])


def step_within_bound(
    Ga: np.ndarray,
    Gb: np.ndarray,
    dt_s: float,
    max_speed_m_s: float,
    max_rot_deg_s: float,
    slack: tuple[float, float] = (0.01, 1.0),
) -> tuple[bool, float, float]:
    """Is the motion from Ga to Gb possible in dt_s seconds? -> (ok, metres, degrees).
    slack (m, deg) covers estimation noise on top of the bound."""
    dm, dd = pose_step(Ga, Gb)
    ok = dm <= max_speed_m_s * dt_s + slack[0] and dd <= max_rot_deg_s * dt_s + slack[1]
    return ok, dm, dd


# --------------------------------------------------------------------------- checks


def texture_share(grey: np.ndarray, stride: int = 8, min_grad: float = 1.0) -> float:
    """(H, W) uint8 grey -> share of points (every `stride` px) whose intensity gradient
    (lightly smoothed, central differences, grey levels / px) exceeds min_grad: about
    0.5-1 on textured views, near 0.1 on a blank wall, where flow is meaningless."""
    g = cv2.GaussianBlur(grey.astype(np.float32), (3, 3), 0.7)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    s = stride // 2
    return float((np.hypot(gx[s::stride, s::stride], gy[s::stride, s::stride]) > min_grad).mean())


def sample_depth(
    depth: np.ndarray, px: np.ndarray, radius: int = 0, band_m: float = 0.05
) -> np.ndarray:
    """Sensor depth at pixels: depth (H, W) m (0 / non-finite invalid), px (M, 2) integer
    (u, v) -> (M,) float64: the median of the valid depths in the (2 radius + 1)^2 window
    around each pixel that lie within band_m of the pixel's own depth (radius 0: the
    pixel itself; a pixel without depth keeps 0). The band keeps a depth edge where it
    is (only the pixel's own side of it is averaged) while a sensor's pixel noise drops
    by about 2 / sqrt(pi n / 2) x for n depths in the band."""
    d = np.asarray(depth)
    # invalid (non-finite) depths read as 0: at the gathered pixels only (the same values)
    valid = lambda a: np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)  # noqa: E731
    u, v = np.asarray(px[:, 0], np.int64), np.asarray(px[:, 1], np.int64)
    c = valid(d[v, u])
    if radius <= 0:
        return c
    H, W = d.shape
    o = np.arange(-radius, radius + 1)
    vv = np.clip(v[:, None, None] + o[None, :, None], 0, H - 1)
    uu = np.clip(u[:, None, None] + o[None, None, :], 0, W - 1)
    win = valid(d[vv, uu]).reshape(len(u), -1)
    keep = (win > 0) & (np.abs(win - c[:, None]) <= band_m)
    srt = np.sort(np.where(keep, win, np.inf), axis=1)  # kept depths first, in order
    n = keep.sum(1)
    lo = srt[np.arange(len(u)), np.maximum((n - 1) // 2, 0)]
    hi = srt[np.arange(len(u)), np.maximum(n // 2, 0)]
    return np.where((c > 0) & (n > 0), 0.5 * (lo + hi), 0.0)


@dataclass
class Agreement:
    """Depth agreement of a warped keyframe: share of the keyframe's valid points that
    land inside the current image (overlap), share of those with a valid current depth
    (observed), and share of the observed ones whose depth agrees (agree)."""

    overlap: float
    observed: float
    agree: float
    n: int


def depth_agreement(
    depth_k: np.ndarray,
    depth_c: np.ndarray,
    K: np.ndarray,
    G_ck: np.ndarray,
    step: int = 2,
    tol_m: float = 0.03,
    tol_rel: float = 0.03,
) -> Agreement:
    """depth_k, depth_c: (h, w) float32 m (0 invalid) of the keyframe and the current frame
    at the same resolution, K their 3x3 intrinsics; G_ck (4, 4) maps keyframe camera
    points into the current camera. Points every `step` px; agreement within
    tol_m + tol_rel * z."""
    h, w = depth_k.shape
    v, u = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    d = depth_k[v, u].astype(np.float64)
    ok = d > 0
    if not ok.any():
        return Agreement(0.0, 0.0, 0.0, 0)
    u, v, d = u[ok], v[ok], d[ok]
    X = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], 1)
    Y = X @ G_ck[:3, :3].T + G_ck[:3, 3]
    z = Y[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    pu = np.round(K[0, 0] * Y[:, 0] / zs + K[0, 2]).astype(np.int64)
    pv = np.round(K[1, 1] * Y[:, 1] / zs + K[1, 2]).astype(np.int64)
    inside = front & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    n = len(d)
    if not inside.any():
        return Agreement(0.0, 0.0, 0.0, n)
    dc = depth_c[pv[inside], pu[inside]].astype(np.float64)
    seen = dc > 0
    zi = z[inside]
    good = seen & (np.abs(dc - zi) < tol_m + tol_rel * zi)
    n_in, n_seen = int(inside.sum()), int(seen.sum())
    return Agreement(n_in / n, n_seen / n_in, (int(good.sum()) / n_seen) if n_seen else 0.0, n)


# --------------------------------------------------------------------------- second estimator


def cloud(depth: np.ndarray, K: np.ndarray, voxel_m: float = 0.03):
    """(h, w) float32 depth (m, 0 invalid) and its 3x3 K -> an Open3D point cloud in the
    camera frame, voxel-downsampled, with normals (for point-to-plane ICP)."""
    import open3d as o3d

    h, w = depth.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    img = o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32))
    p = o3d.geometry.PointCloud.create_from_depth_image(
        img, intr, depth_scale=1.0, depth_trunc=10.0
    )
    p = p.voxel_down_sample(voxel_m)
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=20))
    return p


@dataclass
class IcpResult:
    """G_ck: (4, 4) keyframe camera -> current camera; fitness: share of the keyframe's
    points with a correspondence; rmse_m: their RMS distance; conditioning: see
    `translation_conditioning` (near 0: a degenerate geometry, e.g. one plane or
    two, which leaves a direction of translation free)."""

    G_ck: np.ndarray
    fitness: float
    rmse_m: float
    conditioning: float


def point_to_plane_information(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N, 3) points and unit normals -> (6, 6) information matrix of point-to-plane
    residuals n . (R p + t - q), rotation first: sum of J^T J with J = [p x n, n]."""
    J = np.concatenate([np.cross(p, n), n], 1)
    return J.T @ J / max(1, len(p))


def translation_conditioning(info: np.ndarray) -> float:
    """(6, 6) information matrix, rotation first -> smallest / largest eigenvalue of its
    translation block with the rotation marginalised (Schur complement): near 0 when
    the geometry leaves a direction of translation free (a plane, two planes)."""
    Irr, Irt, Itt = info[:3, :3], info[:3, 3:], info[3:, 3:]
    try:
        S = Itt - Irt.T @ np.linalg.solve(Irr, Irt)
    except np.linalg.LinAlgError:
        return 0.0
    ev = np.linalg.eigvalsh(0.5 * (S + S.T))
    return float(max(ev[0], 0.0) / ev[-1]) if ev[-1] > 0 else 0.0


def icp(
    source, target, G_init: np.ndarray, dists_m: tuple[float, ...] = (0.12, 0.05, 0.02)
) -> IcpResult:
    """Point-to-plane ICP of Open3D clouds, coarse to fine correspondence distances:
    G maps source points onto target, started from G_init (4, 4)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    G = np.asarray(G_init, dtype=np.float64)
    est = reg.TransformationEstimationPointToPlane()
    r = None
    for d in dists_m:
        r = reg.registration_icp(source, target, d, G, est)
        G = np.asarray(r.transformation)
    cond = translation_conditioning(
        point_to_plane_information(np.asarray(target.points), np.asarray(target.normals))
    )
    return IcpResult(G, float(r.fitness), float(r.inlier_rmse), cond)


def rgbd_odometry(
    grey_k: np.ndarray,
    depth_k: np.ndarray,
    grey_c: np.ndarray,
    depth_c: np.ndarray,
    K: np.ndarray,
    G_ck_init: np.ndarray,
    iters: tuple[int, ...] = (10, 5, 3),
    max_depth_diff_m: float = 0.07,
) -> np.ndarray | None:
    """Open3D RGB-D odometry (hybrid term) of the current frame against a keyframe
    (refines a relocalisation; on textureless images its photometric term misleads,
    so the fallback on weak frames is point-to-plane `icp`).

    grey_*: (h, w) uint8, depth_*: (h, w) float32 m at one resolution, K its 3x3;
    G_ck_init: (4, 4) initial keyframe-camera -> current-camera transform.
    Returns the refined G_ck, or None when Open3D reports failure."""
    import open3d as o3d

    h, w = depth_k.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def rgbd(g, d):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(np.stack([g] * 3, -1))),
            o3d.geometry.Image(np.ascontiguousarray(d, dtype=np.float32)),
            depth_scale=1.0,
            depth_trunc=10.0,
            convert_rgb_to_intensity=True,
        )

    option = o3d.pipelines.odometry.OdometryOption(
        iteration_number_per_pyramid_level=o3d.utility.IntVector(list(iters)),
        depth_diff_max=max_depth_diff_m,
    )
    # Open3D's T maps source (current) points into the target (keyframe) camera
    ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
        rgbd(grey_c, depth_c),
        rgbd(grey_k, depth_k),
        intr,
        np.linalg.inv(G_ck_init),
        o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(),
        option,
    )
    if not ok or not np.isfinite(T).all():
        return None
    return np.linalg.inv(np.asarray(T))


# --------------------------------------------------------------------------- relocalisation


@dataclass
class Features:
    """ORB keypoints with a valid depth: xyz (N, 3) float64 in the camera frame,
    desc (N, 32) uint8."""

    xyz: np.ndarray
    desc: np.ndarray


def orb_features(
    grey: np.ndarray, depth: np.ndarray, K: np.ndarray, n: int = 500, orb=None
) -> Features:
    """(H, W) uint8 grey, (h, w) float32 depth (any resolution; sampled at the keypoint
    scaled to it), K: 3x3 of the grey image -> Features."""
    orb = orb or cv2.ORB_create(nfeatures=n, fastThreshold=10)
    kps, desc = orb.detectAndCompute(grey, None)
    if desc is None or not kps:
        return Features(np.zeros((0, 3)), np.zeros((0, 32), np.uint8))
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    H, W = grey.shape
    h, w = depth.shape
    du = np.clip(np.round((uv[:, 0] + 0.5) * w / W - 0.5).astype(np.int64), 0, w - 1)
    dv = np.clip(np.round((uv[:, 1] + 0.5) * h / H - 0.5).astype(np.int64), 0, h - 1)
    d = depth[dv, du].astype(np.float64)
    ok = d > 0.1
    uv, d = uv[ok], d[ok]
    xyz = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * d, (uv[:, 1] - K[1, 2]) / K[1, 1] * d, d], 1)
    return Features(xyz, desc[ok])


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(N, 3) x2 -> (4, 4) rigid T minimising |T P - Q|^2."""
    mp, mq = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - mp).T @ (Q - mq))
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ S @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mq - R @ mp
    return T


@dataclass
class RigidMatch:
    """T: (4, 4) maps points of the first feature set onto the second; inliers: count."""

    T: np.ndarray
    inliers: int
    matches: int


def match_rigid(
    a: Features,
    b: Features,
    iters: int = 200,
    tol_m: float = 0.05,
    rng: np.random.Generator | None = None,
) -> RigidMatch | None:
    """Mutual-nearest ORB matches (Hamming) a -> b, RANSAC over 3-point Kabsch fits,
    refit on the inliers. None when there are fewer than 6 matches."""
    if len(a.desc) < 6 or len(b.desc) < 6:
        return None
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    m = [x for x in bf.match(a.desc, b.desc) if x.distance < 64]
    if len(m) < 6:
        return None
    P = a.xyz[[x.queryIdx for x in m]]
    Q = b.xyz[[x.trainIdx for x in m]]
    rng = rng or np.random.default_rng(0)
    best, best_n = None, 0
    for _ in range(iters):
        idx = rng.choice(len(P), 3, replace=False)
        T = kabsch(P[idx], Q[idx])
        n = int((np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1) < tol_m).sum())
        if n > best_n:
            best, best_n = T, n
    if best is None:
        return RigidMatch(np.eye(4), 0, len(m))
    inl = np.linalg.norm(P @ best[:3, :3].T + best[:3, 3] - Q, axis=1) < tol_m
    if inl.sum() >= 3:
        best = kabsch(P[inl], Q[inl])
        inl = np.linalg.norm(P @ best[:3, :3].T + best[:3, 3] - Q, axis=1) < tol_m
    return RigidMatch(best, int(inl.sum()), len(m))


def interpolate_pose(Ga: np.ndarray, Gb: np.ndarray, s: float) -> np.ndarray:
    """w2c pose a fraction s in [0, 1] of the way from Ga to Gb (geodesic on SE(3))."""
    return exp_np(s * log_np(Gb @ np.linalg.inv(Ga))) @ Ga
