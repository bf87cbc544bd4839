"""Classical peers the benches measure mcnd against, on the same frames.

- `open3d_odometry`: Open3D's frame-to-frame RGB-D odometry (hybrid photometric +
  depth term), chained; the tracking peer.
- with `mcnd.mesh.tsdf.tsdf_fusion` of its poses, the classical RGB-D SLAM peer
  (odometry + TSDF fusion) that bench/mapping.py's `o3d-slam` row times.

Scoring only: nothing here runs inside a daemon.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def open3d_odometry(
    frames: Iterable[tuple[np.ndarray, np.ndarray]], intr, first_pose: np.ndarray
) -> np.ndarray:
    """Chain Open3D RGB-D odometry over (rgb (H, W, 3) uint8, depth (H, W) metres) frames.

    Each frame is registered against the previous one (RGBDOdometryJacobianFromHybridTerm,
    default options, the last step as the initial guess; a failed step repeats the last).
    Returns (N, 4, 4) camera-to-world poses, the first one `first_pose`.
    """
    import open3d as o3d

    K = o3d.camera.PinholeCameraIntrinsic(
        intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy
    )
    option = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def rgbd(rgb: np.ndarray, depth: np.ndarray):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
            depth_scale=1.0,
            depth_trunc=10.0,
            convert_rgb_to_intensity=True,
        )

    poses: list[np.ndarray] = []
    prev = None
    step = np.eye(4)
    for rgb, depth in frames:
        cur = rgbd(rgb, depth)
        if prev is None:
            poses.append(np.asarray(first_pose, dtype=np.float64).copy())
        else:
            # T maps points of the current camera into the previous camera
            ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, prev, K, step, jac, option)
            step = T if ok else step
            poses.append(poses[-1] @ step)
        prev = cur
    return np.stack(poses)
