import json

import numpy as np
import pytest
from data_fixtures import INTR, make_frames, pose, quat_xyzw, write_replica, write_tum

from mcnd.data import open_sequence
from mcnd.data.camera import TUM_INTRINSICS
from mcnd.data.tum import associate, interpolate_poses, pose_to_tum, write_tum_sequence


def test_associate_nearest_within_20ms_each_depth_once():
    rgb = np.array([0.000, 0.033, 0.066, 0.200, 0.210])
    depth = np.array([0.005, 0.030, 0.100, 0.207])
    # 0.066 -> 0.100 is 34 ms: no pair; 0.200 and 0.210 both want 0.207: the closer (0.210) keeps it
    assert associate(rgb, depth) == [(0, 0), (1, 1), (4, 3)]
    assert associate(rgb, depth, max_dt=0.04) == [(0, 0), (1, 1), (2, 2), (4, 3)]
    assert associate(rgb, np.zeros(0)) == []


def test_interpolation_is_linear_plus_slerp():
    from scipy.spatial.transform import Rotation

    q90 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    gt_t = np.array([10.0, 10.4, 20.0])
    gt = np.array([[0, 0, 0, 0, 0, 0, 1], [1, 2, 3, *q90], [1, 2, 3, *q90]], dtype=float)
    T = interpolate_poses(gt_t, gt, np.array([9.9, 10.0, 10.2, 10.3, 10.4, 15.0, 20.5]))
    assert T[0] is None and T[-1] is None  # before / after the GT range
    assert T[5] is None  # inside a 9 s gap of the GT
    np.testing.assert_allclose(T[1], np.eye(4), atol=1e-12)
    half = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    np.testing.assert_allclose(T[2][:3, :3], half, atol=1e-9)
    np.testing.assert_allclose(T[2][:3, 3], [0.5, 1.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(
        T[3][:3, :3], Rotation.from_euler("z", 67.5, degrees=True).as_matrix(), atol=1e-9
    )
    np.testing.assert_allclose(T[4][:3, 3], [1, 2, 3], atol=1e-12)
    # round trip through the TUM line form
    np.testing.assert_allclose(
        pose_to_tum(T[2])[3:], Rotation.from_matrix(half).as_quat(), atol=1e-9
    )


def test_reads_tum_folder_with_offset_depth_and_partial_gt(tmp_path):
    frames = make_frames(6)
    gt_times = np.array([f.timestamp for f in frames[1:5]])  # no GT for frame 0 and 5
    path = write_tum(tmp_path, frames, gt_times=gt_times)
    seq = open_sequence(path)
    assert seq.layout == "tum" and len(seq) == 6 and seq.depth_scale == 5000
    assert seq.intrinsics == TUM_INTRINSICS["freiburg1"]  # by the folder name
    (path / "cam.json").write_text(
        json.dumps({"width": 32, "height": 24, "fx": 30, "fy": 31, "cx": 15.5, "cy": 11.5})
    )
    seq = open_sequence(path)  # the fixture's images are 32x24, not freiburg1's 640x480
    assert seq.intrinsics == INTR
    poses = seq.gt_poses()
    assert poses[0] is None and poses[5] is None and seq.has_gt_poses
    for i in range(1, 5):
        np.testing.assert_allclose(poses[i], pose(i), atol=1e-6)
    f = seq.frame(2)
    assert f.timestamp == pytest.approx(1000 + 2 / 30)
    np.testing.assert_array_equal(f.rgb, frames[2].rgb)  # png is lossless
    np.testing.assert_allclose(f.depth, frames[2].depth, atol=1 / 5000)


def test_tum_gt_interpolated_between_samples(tmp_path):
    frames = make_frames(3)
    path = write_tum(tmp_path, frames, gt_times=np.array([0.0, 2 / 30]))  # GT only at frames 0, 2
    mid = open_sequence(path).gt_poses()[1]
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_quat([quat_xyzw(pose(0)[:3, :3]), quat_xyzw(pose(2)[:3, :3])])
    np.testing.assert_allclose(mid[:3, :3], Slerp([0, 1], rots)([0.5]).as_matrix()[0], atol=1e-6)
    np.testing.assert_allclose(mid[:3, 3], (pose(0)[:3, 3] + pose(2)[:3, 3]) / 2, atol=1e-6)


def test_cam_json_in_folder_overrides_freiburg(tmp_path):
    path = write_tum(tmp_path, make_frames(2), name="rgbd_dataset_freiburg2_desk")
    assert open_sequence(path).intrinsics == TUM_INTRINSICS["freiburg2"]
    (path / "cam.json").write_text(
        json.dumps({"width": 32, "height": 24, "fx": 9, "fy": 9, "cx": 1, "cy": 2})
    )
    seq = open_sequence(path)
    assert seq.intrinsics.fx == 9 and seq.depth_scale == 5000
    assert seq.frame(0).depth.shape == (24, 32)


def test_tum_writer_round_trip(tmp_path):
    frames = make_frames(4)
    src = open_sequence(write_replica(tmp_path, frames))
    out = write_tum_sequence(src, tmp_path / "tum")
    seq = open_sequence(out)
    assert seq.layout == "tum" and len(seq) == 4 and seq.intrinsics == INTR
    assert sorted(p.name for p in out.iterdir()) == [
        "cam.json",
        "depth",
        "depth.txt",
        "groundtruth.txt",
        "rgb",
        "rgb.txt",
    ]
    for i in range(4):
        a, b = src.frame(i), seq.frame(i)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth, b.depth, atol=1 / 5000)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
