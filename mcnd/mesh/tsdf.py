"""The classical peer: Open3D's scalable TSDF fusion of a sequence's frames at given poses."""

from __future__ import annotations

import numpy as np


def tsdf_fusion(frames, intr, voxel: float = 0.02, depth_trunc: float = 8.0):
    """Fuse (rgb (H, W, 3) uint8, depth (H, W) metres, c2w (4, 4)) triples -> (open3d
    TriangleMesh, number of observed voxels). Truncation 4 voxels, RGB8 colour."""
    import open3d as o3d

    cam = o3d.camera.PinholeCameraIntrinsic(
        intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy
    )
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel,
        sdf_trunc=4 * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
    )
    for rgb, depth, c2w in frames:
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)),
            depth_scale=1.0,
            depth_trunc=depth_trunc,
            convert_rgb_to_intensity=False,
        )
        vol.integrate(rgbd, cam, np.linalg.inv(c2w))
    return vol.extract_triangle_mesh(), len(vol.extract_voxel_point_cloud().points)
