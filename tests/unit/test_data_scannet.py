import numpy as np
import pytest
from data_fixtures import INTR, make_frames, write_scannet

from mcnd.data import detect_layout, open_sequence


def test_reads_scannet_export_colour_resized_to_depth(tmp_path):
    frames = make_frames(4)
    path = write_scannet(tmp_path, frames, colour_scale=2)
    assert detect_layout(path) == "scannet"
    seq = open_sequence(path)
    assert len(seq) == 4 and seq.depth_scale == 1000 and seq.intrinsics == INTR
    f = seq.frame(3)
    assert f.rgb.shape == (24, 32, 3) and f.depth.shape == (24, 32)
    assert np.abs(f.rgb.astype(int) - frames[3].rgb).mean() < 4
    np.testing.assert_allclose(f.depth, frames[3].depth, atol=1e-3)
    np.testing.assert_allclose(f.pose, frames[3].pose, atol=1e-9)
    assert f.timestamp == pytest.approx(3 / 30)


def test_scannet_inf_pose_is_missing_and_numbering_is_numeric(tmp_path):
    frames = make_frames(12)
    path = write_scannet(tmp_path, frames)
    bad = np.full((4, 4), -np.inf)
    np.savetxt(path / "pose" / "10.txt", bad)
    (path / "pose" / "2.txt").write_text(" ".join(["nan"] * 16))
    seq = open_sequence(path, stride=2)  # frames 0 2 4 6 8 10, in numeric (not text) order
    poses = seq.gt_poses()
    assert len(seq) == 6 and poses[1] is None and poses[5] is None and seq.has_gt_poses
    np.testing.assert_allclose(poses[4], frames[8].pose, atol=1e-9)


def test_scannet_resize(tmp_path):
    seq = open_sequence(write_scannet(tmp_path, make_frames(2)), resize=(64, 48))
    assert seq.intrinsics == INTR.scaled(64, 48)
    assert seq.frame(1).rgb.shape == (48, 64, 3)
