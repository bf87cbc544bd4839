"""mcnd info / split / convert, and every bad-input case: exit 2, one line naming file + problem."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from data_fixtures import make_frames, write_replica, write_scannet, write_tum

from cli.main import main

ROOT = Path(__file__).resolve().parents[2]


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def expect_error(capsys, argv, *parts):
    rc, out, err = run(capsys, *argv)
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for p in parts:
        assert str(p) in lines[0], lines[0]


@pytest.fixture
def replica(tmp_path):
    return write_replica(tmp_path, make_frames(4))


def test_info_json_and_table(capsys, replica):
    rc, out, _ = run(capsys, "info", replica, "--json", "--stride", "2", "--resize", "16x12")
    assert rc == 0
    d = json.loads(out)
    assert d["layout"] == "replica" and d["frames"] == 2 and (d["width"], d["height"]) == (16, 12)
    assert d["intrinsics"]["fx"] == pytest.approx(15.0) and d["depth_scale"] == 6553.5
    assert d["gt_poses"] == 2
    rc, out, _ = run(capsys, "info", replica)
    assert rc == 0 and "replica" in out and "32x24" in out and "4 of 4" in out


def test_split_and_convert_commands(capsys, tmp_path, replica):
    rc, out, _ = run(capsys, "split", replica, tmp_path / "s", "--agents", "2", "--overlap", "0.25")
    assert rc == 0 and "agent2" in out
    assert json.loads((tmp_path / "s" / "split.json").read_text())["agents"][0]["stop"] == 3
    rc, _, _ = run(capsys, "convert", tmp_path / "s" / "agent2", tmp_path / "t", "--to", "tum")
    assert rc == 0
    rc, out, _ = run(capsys, "info", tmp_path / "t", "--json")
    assert json.loads(out)["layout"] == "tum" and json.loads(out)["frames"] == 3
    rc, _, _ = run(capsys, "convert", tmp_path / "t", tmp_path / "r", "--to", "replica")
    assert rc == 0 and len(list((tmp_path / "r" / "results").glob("depth*.png"))) == 3


def test_missing_image(capsys, replica, tmp_path):
    (replica / "results" / "depth000002.png").unlink()
    expect_error(capsys, ["info", replica], "results", "frame 2 has no matching depth")
    tum = write_tum(tmp_path, make_frames(3))
    (tum / "rgb" / sorted(p.name for p in (tum / "rgb").iterdir())[1]).unlink()
    expect_error(capsys, ["info", tum], "rgb/1000.033333.png", "colour image is missing")


def test_corrupt_image(capsys, replica, tmp_path):
    (replica / "results" / "frame000001.jpg").write_bytes(b"\xff\xd8garbage")
    expect_error(
        capsys, ["convert", replica, tmp_path / "o"], "frame000001.jpg", "cannot be decoded"
    )


def test_depth_of_wrong_dtype_and_shape(capsys, replica, tmp_path):
    d = replica / "results" / "depth000001.png"
    cv2.imwrite(str(d), np.zeros((24, 32), np.uint8))
    expect_error(
        capsys, ["convert", replica, tmp_path / "o1"], "depth000001.png", "16-bit, got uint8"
    )
    cv2.imwrite(str(d), np.zeros((10, 10), np.uint16))
    expect_error(
        capsys, ["convert", replica, tmp_path / "o2"], "depth000001.png", "10x10, camera says 32x24"
    )


def test_count_mismatch_images_poses(capsys, replica, tmp_path):
    traj = replica / "traj.txt"
    traj.write_text("".join(traj.read_text().splitlines(keepends=True)[:3]))
    expect_error(capsys, ["info", replica], "traj.txt", "3 poses for 4 frames")
    scan = write_scannet(tmp_path, make_frames(3))
    (scan / "pose" / "1.txt").unlink()
    expect_error(
        capsys, ["info", scan], "pose", "2 pose files for 3 depth images", "no pose for frame 1"
    )


def test_unknown_layout(capsys, tmp_path, replica):
    (tmp_path / "empty").mkdir()
    expect_error(capsys, ["info", tmp_path / "empty"], "empty", "unknown layout")
    expect_error(capsys, ["info", tmp_path], "unknown layout", "sequences inside it: seq")
    expect_error(
        capsys, ["info", replica, "--layout", "kitti"], "--layout", "unknown layout 'kitti'"
    )
    expect_error(capsys, ["info", tmp_path / "nope"], "nope", "no such file or folder")


def test_camera_file_missing_fields(capsys, replica, tmp_path):
    (replica / "cam.json").write_text(json.dumps({"width": 32, "height": 24, "fx": 30}))
    expect_error(capsys, ["info", replica], "cam.json", "missing field(s): fy, cx, cy")
    (replica / "cam.json").write_text("{not json")
    expect_error(capsys, ["info", replica], "cam.json", "not a readable JSON")
    (replica / "cam.json").unlink()
    expect_error(capsys, ["info", replica], "no cam.json or cam_params.json")
    expect_error(
        capsys,
        ["info", replica, "--camera", tmp_path / "x.json"],
        "x.json",
        "camera file not found",
    )


def test_non_finite_poses(capsys, replica, tmp_path):
    traj = replica / "traj.txt"
    lines = traj.read_text().splitlines()
    lines[2] = " ".join(["nan"] * 16)
    traj.write_text("\n".join(lines) + "\n")
    expect_error(capsys, ["info", replica], "traj.txt", "line 3", "non-finite")
    tum = write_tum(tmp_path, make_frames(3))
    gt = tum / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    vals = lines[2].split()
    vals[1] = "inf"  # tx of the second GT sample
    lines[2] = " ".join(vals)
    gt.write_text("\n".join(lines) + "\n")
    expect_error(capsys, ["info", tum], "groundtruth.txt", "line 3", "non-finite")


def test_bad_resize_and_stride(capsys, replica):
    expect_error(capsys, ["info", replica, "--resize", "320by240"], "--resize", "WIDTHxHEIGHT")
    expect_error(capsys, ["info", replica, "--resize", "0x240"], "--resize")
    expect_error(capsys, ["info", replica, "--stride", "0"], "--stride", "must be >= 1")


def test_cli_prints_no_traceback(tmp_path):
    (tmp_path / "empty").mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "cli.main", "info", str(tmp_path / "empty")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr + r.stdout
    assert r.stderr.strip().count("\n") == 0 and "unknown layout" in r.stderr


def test_start_rejects_a_global_mesh_peer_step_below_one(capsys, replica, tmp_path):
    argv = ["start", "--agent", "1", "--data", replica, "--out", tmp_path / "run"]
    argv += ["--set", "fusion.global_mesh_peer_step=0"]
    expect_error(capsys, argv, "fusion.global_mesh_peer_step", "must be >= 1")
