import json
from pathlib import Path

import numpy as np
import pytest
from data_fixtures import INTR, make_frames, write_replica

from mcnd.data import detect_layout, open_sequence
from mcnd.data.camera import TUM_INTRINSICS, parse_size, read_camera_file, tum_intrinsics_for
from mcnd.errors import InputError

SAMPLE = Path("/work/shared/data/replica_office0_sample")


def backproject(depth: np.ndarray, K: np.ndarray, T: np.ndarray, step: int) -> np.ndarray:
    """(M, 3) world points of the valid pixels on a `step` grid: T @ (d K^-1 [u, v, 1])."""
    v, u = np.mgrid[0 : depth.shape[0] : step, 0 : depth.shape[1] : step]
    d = depth[v, u]
    ok = d > 0
    pix = np.stack([u[ok], v[ok], np.ones(ok.sum())], 0).astype(np.float64)
    cam = (np.linalg.inv(K) @ pix) * d[ok]
    return (T[:3, :3] @ cam + T[:3, 3:4]).T


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="shared Replica sample not present")
def test_real_replica_sample_lands_on_gt_mesh():
    import open3d as o3d

    seq = open_sequence(SAMPLE / "office0")
    assert detect_layout(SAMPLE / "office0") == "replica"
    assert len(seq) == 4 and seq.has_gt_poses and seq.depth_scale == 6553.5
    assert (seq.intrinsics.width, seq.intrinsics.height) == (1200, 680)
    mesh = o3d.t.io.read_triangle_mesh(str(SAMPLE / "office0_mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    for i in (0, 3):
        f = seq.frame(i)
        assert f.rgb.shape == (680, 1200, 3) and f.rgb.dtype == np.uint8
        assert f.depth.dtype == np.float32 and 0.1 < np.median(f.depth[f.depth > 0]) < 10
        pts = backproject(f.depth, seq.intrinsics.K, f.pose, step=8)
        dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
        assert np.median(dist) < 0.02, np.median(dist)  # measured 1.3 mm; the issue asks < 6 cm
        # a wrong pose must not pass: shifting the camera by 30 cm moves points off the mesh
        off = f.pose.copy()
        off[:3, 3] += [0.3, 0.0, 0.0]
        bad = scene.compute_distance(
            o3d.core.Tensor(backproject(f.depth, seq.intrinsics.K, off, 8).astype(np.float32))
        )
        assert np.median(bad.numpy()) > 2 * np.median(dist)


def test_reads_what_the_writer_wrote(tmp_path):
    frames = make_frames(5)
    path = write_replica(tmp_path, frames)
    seq = open_sequence(path)
    assert seq.layout == "replica" and len(seq) == 5 and seq.intrinsics == INTR
    for i in (0, 4):
        f = seq.frame(i)
        assert f.index == i and f.timestamp == pytest.approx(i / 30)
        np.testing.assert_allclose(f.depth, frames[i].depth, atol=1 / 6553.5)
        assert f.depth[0, 0] == 0
        assert np.abs(f.rgb.astype(int) - frames[i].rgb).mean() < 4  # jpg
        np.testing.assert_allclose(f.pose, frames[i].pose, atol=1e-9)


def test_replica_camera_form_in_parent(tmp_path):
    path = write_replica(tmp_path, make_frames(2), cam="replica")
    assert not (path / "cam.json").exists()
    seq = open_sequence(path, "replica")
    assert seq.intrinsics == INTR and seq.depth_scale == 6553.5


def test_stride_max_frames_resize_and_camera_override(tmp_path):
    frames = make_frames(7)
    path = write_replica(tmp_path, frames)
    seq = open_sequence(path, stride=2, max_frames=3, resize=(16, 12))
    assert len(seq) == 3
    assert seq.intrinsics == INTR.scaled(16, 12)
    assert seq.intrinsics.fx == pytest.approx(15.0) and seq.intrinsics.cx == pytest.approx(7.5)
    f = seq.frame(2)
    assert f.rgb.shape == (12, 16, 3) and f.depth.shape == (12, 16)
    assert f.timestamp == pytest.approx(4 / 30)
    np.testing.assert_allclose(f.pose, frames[4].pose, atol=1e-9)
    assert [seq.source_index(i) for i in range(3)] == [0, 2, 4]

    cam = tmp_path / "other.json"
    cam.write_text(
        json.dumps(
            {
                "width": 32,
                "height": 24,
                "fx": 50,
                "fy": 51,
                "cx": 16,
                "cy": 12,
                "depth_scale": 13107.0,
            }
        )
    )
    seq = open_sequence(path, camera=cam)
    assert seq.intrinsics.fx == 50 and seq.depth_scale == 13107.0
    np.testing.assert_allclose(seq.frame(1).depth, frames[1].depth / 2, atol=1e-4)


def test_frames_are_read_lazily(tmp_path):
    path = write_replica(tmp_path, make_frames(3))
    (path / "results" / "frame000001.jpg").write_bytes(b"not a jpeg")
    seq = open_sequence(path)  # opening does not read images
    seq.frame(0)
    with pytest.raises(InputError, match="frame000001.jpg: colour image cannot be decoded"):
        seq.frame(1)


def test_camera_files_and_helpers(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"camera": {"w": 640, "h": 480, "fx": 1, "fy": 2, "cx": 3, "cy": 4}}))
    spec = read_camera_file(p)
    assert spec.intrinsics.width == 640 and spec.depth_scale is None
    p.write_text(json.dumps({"width": 640, "height": 480, "fx": 1, "fy": "x", "cx": 3, "cy": 4}))
    with pytest.raises(InputError, match="fy must be a finite number"):
        read_camera_file(p)
    assert (
        tum_intrinsics_for(tmp_path / "rgbd_dataset_freiburg3_office")
        == TUM_INTRINSICS["freiburg3"]
    )
    assert tum_intrinsics_for(tmp_path / "mine").fx == 525.0
    assert parse_size("320x240") == (320, 240) and parse_size("64X48") == (64, 48)
    for bad in ("320", "0x240", "axb", "320x240x3", "-3x4"):
        with pytest.raises(InputError, match="--resize"):
            parse_size(bad)
