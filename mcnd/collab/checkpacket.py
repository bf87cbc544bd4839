"""What a geometric check of one keyframe needs, and the check itself (no images travel).

A keyframe's check features are sparse SIFT keypoints (detected on the image
upsampled 2x, so a 160x120 frame still has scale-space room), each with its
descriptor (uint8, 64 values by default: each pair of neighbouring orientation bins summed, which at equal bytes beat 128 values on the synthetic pair, 36 vs 10 verified keyframe pairs) and its 3-D point in the keyframe's
camera frame from the depth; plus a grid of depth points with normals for
point-to-plane ICP: a coarse one that travels and, for the own keyframe of a
check, a dense one as the ICP target (no bytes: the own depth is at hand). On
the wire (protocol CheckPacket) points are int16 millimetres and normals int8,
so a keyframe's packet stays under 20 kB.

    f = extract_features(rgb, depth, intrinsics)            # KeyframeFeatures
    r = verify_pair(mine, theirs, thresholds, rng)          # CheckOutcome: T, inliers, rmse
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mcnd.collab.align import (
    icp_point_to_plane,
    kabsch,
    ransac_rigid,
    rigid_error,
    transform,
)
from mcnd.types import Intrinsics


@dataclass
class KeyframeFeatures:
    """Sparse check features of one keyframe, all in its camera frame (OpenCV axes).

    keypoints (M, 2) float32 pixels; points (M, 3) float32 metres; features
    (M, F) uint8 descriptors; cloud (P, 3) float32 metres, normals (P, 3)
    float32 unit vectors of the same P grid points (what travels); target_cloud
    (Q, 3), target_normals (Q, 3): a denser grid of the same depth, the ICP
    target when this keyframe is the own end of a check (None for a peer's:
    the check then uses cloud).
    """

    keypoints: np.ndarray
    points: np.ndarray
    features: np.ndarray
    cloud: np.ndarray
    normals: np.ndarray
    target_cloud: np.ndarray | None = None
    target_normals: np.ndarray | None = None

    def icp_target(self) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) points and (Q, 3) normals ICP aligns a peer's cloud to."""
        if self.target_cloud is not None and self.target_normals is not None:
            return self.target_cloud, self.target_normals
        return self.cloud, self.normals


def backproject_pixels(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(M, 2) pixels, their (M,) depths, (3, 3) K -> (M, 3) camera-frame points."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=1)


def smooth_depth_at(depth: np.ndarray, uv: np.ndarray, max_jump: float = 0.05) -> np.ndarray:
    """Bilinear depth (M,) at (M, 2) sub-pixel positions; 0 where the 4x4 neighbourhood
    has a missing depth or spans more than max_jump (relative): a keypoint on a depth
    edge has no reliable 3-D point."""
    h, w = depth.shape
    if not len(uv):
        return np.zeros(0)
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    inside = (x0 >= 1) & (y0 >= 1) & (x0 < w - 2) & (y0 < h - 2)
    x0, y0 = np.clip(x0, 1, w - 3), np.clip(y0, 1, h - 3)
    oy, ox = np.mgrid[-1:3, -1:3]
    nb = depth[y0[:, None, None] + oy, x0[:, None, None] + ox].reshape(len(uv), -1)
    ok = inside & (nb.min(1) > 0) & (nb.max(1) - nb.min(1) < max_jump * nb.max(1))
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    d = (
        depth[y0, x0] * (1 - fx) * (1 - fy)
        + depth[y0, x0 + 1] * fx * (1 - fy)
        + depth[y0 + 1, x0] * (1 - fx) * fy
        + depth[y0 + 1, x0 + 1] * fx * fy
    )
    return np.where(ok, d, 0.0).astype(np.float64)


def grid_cloud(
    depth: np.ndarray, K: np.ndarray, stride: int, normal_px: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres -> (P, 3) points on a stride grid and (P, 3) unit normals.

    Normals from the cross product of the differences of the points normal_px
    pixels either side, oriented towards the camera; pixels whose neighbourhood
    has a missing depth or a depth jump over 5 % a pixel of span are dropped. One
    pixel either side leaves a normal to the depth noise: 3.5 mm of noise at 1.5 m
    against 6.5 mm between the points (320x240) tilts it by tens of degrees, and
    point-to-plane ICP slides along the tilted planes.
    """
    h, w = depth.shape
    r = max(1, int(normal_px))
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    ys = np.arange(stride // 2, h - r, stride)
    xs = np.arange(stride // 2, w - r, stride)
    ys, xs = ys[ys >= r], xs[xs >= r]
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    yy, xx = yy.ravel(), xx.ravel()
    c = P[yy, xx]
    dx = P[yy, xx + r] - P[yy, xx - r]
    dy = P[yy + r, xx] - P[yy - r, xx]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=1)
    zs = np.stack([z[yy, xx], z[yy, xx + r], z[yy, xx - r], z[yy + r, xx], z[yy - r, xx]], 1)
    ok = (zs.min(1) > 0) & (nn > 1e-12)
    ok &= (zs.max(1) - zs.min(1)) < 0.05 * r * np.maximum(zs[:, 0], 1e-6)
    n = n[ok] / nn[ok, None]
    c = c[ok]
    n *= np.where((n * c).sum(1) > 0, -1.0, 1.0)[:, None]  # face the camera
    return c.astype(np.float32), n.astype(np.float32)


def extract_features(
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    max_features: int = 150,
    feature_dims: int = 64,
    cloud_points: int = 1000,
    target_points: int = 4000,
    normal_px: int | None = None,
    contrast: float = 0.04,
    min_contrast: float = 0.01,
) -> KeyframeFeatures:
    """Check features of one RGB-D keyframe.

    rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid). SIFT on
    the grey image upsampled 2x at SIFT's contrast threshold `contrast`
    (OpenCV's default), again at min_contrast when fewer than max_features
    keypoints with depth come out (weak texture: 16 instead of 150 on the
    texture-0.3 room); keypoints without valid depth are dropped and the
    max_features strongest kept; feature_dims 64 sums each pair of
    neighbouring orientation bins (half the bytes). The ICP grids' strides are
    chosen so that at most about cloud_points (the one that travels) and
    target_points (the own ICP target; 0: none) points remain; normals from
    normal_px pixels either side (None: width / 64, 5 px at 320x240).
    """
    if feature_dims not in (64, 128):
        raise ValueError(f"feature_dims must be 64 or 128, got {feature_dims}")
    K = intrinsics.K
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    up = cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    h, w = depth.shape
    for c in (contrast, min_contrast) if min_contrast < contrast else (contrast,):
        sift = cv2.SIFT_create(nfeatures=4 * max_features, contrastThreshold=c)
        kps, des = sift.detectAndCompute(up, None)
        if des is None or not kps:
            uv = np.zeros((0, 2), np.float32)
            des = np.zeros((0, 128), np.float32)
            resp = np.zeros(0)
        else:
            uv = np.array([k.pt for k in kps], np.float64) / 2 - 0.25  # back to pixel centres
            resp = np.array([k.response for k in kps])
        d = smooth_depth_at(depth, uv)
        keep = np.flatnonzero(d > 0)
        if len(keep) >= max_features:
            break
    keep = keep[np.argsort(-resp[keep], kind="stable")][:max_features]
    uv, d, des = uv[keep], d[keep], des[keep]
    if feature_dims == 64:
        des = des.reshape(len(des), 16, 4, 2).sum(-1).reshape(len(des), 64)
        des = des * (128 / 181)  # the pair sums have up to twice the range; keep uint8 room
    feats = np.clip(np.rint(des), 0, 255).astype(np.uint8)
    pts = backproject_pixels(uv, d, K).astype(np.float32)
    n_valid = max(int((depth > 0).sum()), 1)
    r = max(1, round(w / 64)) if normal_px is None else normal_px

    def grid(n_pts: int) -> tuple[np.ndarray, np.ndarray]:
        stride = max(2, int(np.ceil(np.sqrt(n_valid / max(n_pts, 1)))))
        return grid_cloud(depth, K, stride, r)

    cloud, normals = grid(cloud_points)
    tc, tn = grid(target_points) if target_points > 0 else (None, None)
    return KeyframeFeatures(uv.astype(np.float32), pts, feats, cloud, normals, tc, tn)


def match_features(a: np.ndarray, b: np.ndarray, ratio: float = 0.9) -> np.ndarray:
    """(Ma, F), (Mb, F) uint8 descriptors -> (K, 2) int64 index pairs: mutual nearest
    neighbours in L2 that also pass Lowe's ratio test (best < ratio * second best)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    x = a.astype(np.float32)
    y = b.astype(np.float32)
    d2 = (x * x).sum(1)[:, None] - 2 * x @ y.T + (y * y).sum(1)[None]
    d2 = np.maximum(d2, 0)
    ab = d2.argmin(1)
    ba = d2.argmin(0)
    i = np.arange(len(a))
    mutual = ba[ab] == i
    part = np.partition(d2, 1, axis=1)[:, :2]
    lowe = part[:, 0] < (ratio * ratio) * part[:, 1]
    keep = mutual & lowe
    return np.stack([i[keep], ab[keep]], axis=1).astype(np.int64)


@dataclass
class CheckThresholds:
    """When a geometric check is accepted (measured on the synthetic scenes, see the note).

    ransac_m: inlier distance of RANSAC; min_inliers, min_inlier_ratio: of the
    putative matches; icp_max_dist_m: ICP correspondence gate; max_icp_rmse_m:
    point-to-plane residual; min_icp_fitness: share of the ICP cloud with a
    correspondence; max_icp_shift_m / max_icp_shift_deg: how far ICP may move
    away from the RANSAC estimate (further: the weak path below).
    weak_min_inliers: fewer RANSAC inliers than min_inliers (but this many) still pass
    when the dense ICP verifies the pair (and so does a pair whose ICP moves beyond
    max_icp_shift: the weak path): ICP fitness >= weak_min_fitness (a third of
    the peer's cloud on the own surfaces), and the inliers agree with ICP's motion as on
    the strong path; ICP may then move up to weak_max_icp_shift_m / _deg from RANSAC
    (a few inliers on one patch leave RANSAC's rotation loose: 5-27 cm off on the
    texture-0.3 room, which ICP brings to under 1 cm). No non-overlapping pair of the
    bench's rooms reached 5 inliers (at most 3; see the note).
    """

    ransac_m: float = 0.03
    min_inliers: int = 12
    min_inlier_ratio: float = 0.15
    icp_max_dist_m: float = 0.05
    max_icp_rmse_m: float = 0.025
    min_icp_fitness: float = 0.05
    max_icp_shift_m: float = 0.05
    max_icp_shift_deg: float = 3.0
    anchor_weight: float = 1.0
    weak_min_inliers: int = 5
    weak_min_fitness: float = 0.3
    weak_max_icp_shift_m: float = 0.3
    weak_max_icp_shift_deg: float = 10.0


@dataclass
class CheckOutcome:
    """A geometric check of keyframe a (mine) against keyframe b (theirs).

    T_ab (4, 4) maps b's camera frame into a's; matches: putative feature
    matches; inliers: RANSAC inliers; rmse_m: their residual; icp_rmse_m,
    icp_fitness: of the refinement; accepted and the reason when not; weak: fewer than
    min_inliers RANSAC inliers or ICP beyond max_icp_shift from RANSAC (accepted only on
    the weak path's ICP gates).
    """

    T_ab: np.ndarray
    matches: int
    inliers: int
    rmse_m: float
    icp_rmse_m: float
    icp_fitness: float
    accepted: bool
    reason: str = ""
    weak: bool = False


def verify_pair(
    a: KeyframeFeatures,
    b: KeyframeFeatures,
    thr: CheckThresholds,
    rng: np.random.Generator,
) -> CheckOutcome:
    """Match features, RANSAC on the 3-D/3-D matches, point-to-plane ICP of b's cloud onto
    a's ICP target (its dense grid when a is an own keyframe).

    Returns the outcome with T_ab (b's camera frame -> a's) and the reason of a
    rejection: too few matches or inliers, a low inlier ratio, an ICP that
    diverges from RANSAC, a high ICP residual or a low ICP overlap. With
    weak_min_inliers..min_inliers - 1 inliers (weak texture, strong noise), or
    when ICP moves more than max_icp_shift from RANSAC's start, the check takes
    the weak path: ICP may move up to weak_max_icp_shift from that start, and
    must then find at least weak_min_fitness of b's cloud on a's surfaces.
    """
    eye = np.eye(4)
    m = match_features(a.features, b.features)
    if len(m) < thr.min_inliers:
        return CheckOutcome(eye, len(m), 0, 0.0, 0.0, 0.0, False, "too few matches")
    src = b.points[m[:, 1]].astype(np.float64)
    dst = a.points[m[:, 0]].astype(np.float64)
    r = ransac_rigid(src, dst, thr.ransac_m, rng)
    if r is None or r.n_inliers < min(thr.weak_min_inliers, thr.min_inliers):
        n = 0 if r is None else r.n_inliers
        return CheckOutcome(eye, len(m), n, 0.0, 0.0, 0.0, False, "too few inliers")
    weak = r.n_inliers < thr.min_inliers
    if r.n_inliers < thr.min_inlier_ratio * len(m):
        return CheckOutcome(r.T, len(m), r.n_inliers, r.rmse_m, 0, 0, False, "low inlier ratio")
    a_cloud, a_normals = a.icp_target()
    if len(b.cloud) >= 6 and len(a_cloud) >= 6:
        icp = icp_point_to_plane(
            b.cloud, a_cloud, a_normals, r.T, thr.icp_max_dist_m,
            anchors=(src[r.inliers], dst[r.inliers]), anchor_weight=thr.anchor_weight,
        )  # fmt: skip
        # the sparse inliers stay in the final fit too: ICP must agree with them
        T = icp.T
        dt, dr = rigid_error(T, r.T)
        inl_err = np.linalg.norm(transform(T, src[r.inliers]) - dst[r.inliers], axis=1)
        # a loose RANSAC start (more than max_icp_shift from ICP) takes the weak path too
        weak = weak or dt > thr.max_icp_shift_m or dr > thr.max_icp_shift_deg
        out = CheckOutcome(
            T, len(m), r.n_inliers, float(np.sqrt((inl_err**2).mean())), icp.rmse_m,
            icp.fitness, False, weak=weak,
        )  # fmt: skip
        if dt > thr.weak_max_icp_shift_m or dr > thr.weak_max_icp_shift_deg:
            out.reason = "ICP moved away from RANSAC"
        elif icp.rmse_m > thr.max_icp_rmse_m:
            out.reason = "ICP residual too high"
        elif icp.fitness < thr.min_icp_fitness:
            out.reason = "ICP overlap too low"
        elif out.rmse_m > thr.ransac_m:
            out.reason = "inliers disagree with ICP"
        elif weak and icp.fitness < thr.weak_min_fitness:
            out.reason = "weak inliers and too little ICP overlap"
        else:
            out.accepted = True
        return out
    T = kabsch(src[r.inliers], dst[r.inliers])
    reason = "too few inliers" if weak else "no ICP cloud"
    return CheckOutcome(T, len(m), r.n_inliers, r.rmse_m, 0.0, 0.0, False, reason, weak=weak)


def to_packet(
    f: KeyframeFeatures,
    *,
    request_id: int,
    kf_id: int,
    intrinsics: Intrinsics,
    pose: np.ndarray,
):
    """KeyframeFeatures -> protocol CheckPacket: points as int16 mm (points beyond
    +-32.767 m dropped), normals as int8, keypoints as float16."""
    from protocol.messages import CHECK_POINT_MAX_M, CheckPacket

    ok = np.all(np.abs(f.points) < CHECK_POINT_MAX_M, axis=1) & (f.points[:, 2] > 0.0005)
    okc = np.all(np.abs(f.cloud) < CHECK_POINT_MAX_M, axis=1)
    nq = np.clip(np.rint(f.normals[okc] * 127), -127, 127).astype(np.int8)
    okn = np.abs(nq.astype(np.int32)).sum(1) > 0
    return CheckPacket(
        request_id=int(request_id),
        kf_id=int(kf_id),
        width=int(intrinsics.width),
        height=int(intrinsics.height),
        intrinsics=np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy]),
        pose=np.asarray(pose, np.float64),
        keypoints=f.keypoints[ok].astype(np.float16),
        points=np.rint(f.points[ok] * 1000).astype(np.int16),
        features=np.ascontiguousarray(f.features[ok]),
        cloud=np.rint(f.cloud[okc][okn] * 1000).astype(np.int16),
        normals=nq[okn],
    )


def from_packet(pkt) -> KeyframeFeatures:
    """protocol CheckPacket (already checked by the codec) -> KeyframeFeatures in metres."""
    n = pkt.normals.astype(np.float32)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
    return KeyframeFeatures(
        pkt.keypoints.astype(np.float32),
        pkt.points.astype(np.float32) / 1000,
        pkt.features,
        pkt.cloud.astype(np.float32) / 1000,
        n,
    )
