"""Bad sensor data in the middle of a sequence: `mcnd run` warns once per bad frame, skips
it (or tracks it on what is valid), goes on, and writes everything for the frames it used."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from tests.e2e.test_slam_layouts import CHEAP

HOLES, BLACK, NO_DEPTH, TRUNCATED, CORRUPT_RGB = 5, 9, 13, 17, 20


def _png16(path, img):
    assert cv2.imwrite(str(path), img.astype(np.uint16))


@pytest.fixture
def bad_sequence(synth_scene, tmp_path):
    src = synth_scene(agents=1, frames=24, width=160, height=120, noise="kinect", seed=2)
    data = tmp_path / "seq"
    shutil.copytree(src / "agent1", data)
    res = data / "results"
    # depth holes: four zeroed 30x30 patches (a third of the image still valid is plenty)
    d = cv2.imread(str(res / f"depth{HOLES:06d}.png"), cv2.IMREAD_UNCHANGED)
    for y, x in ((10, 10), (10, 100), (70, 30), (60, 110)):
        d[y : y + 30, x : x + 30] = 0
    _png16(res / f"depth{HOLES:06d}.png", d)
    # an all-black colour frame
    rgb = cv2.imread(str(res / f"frame{BLACK:06d}.jpg"))
    assert cv2.imwrite(str(res / f"frame{BLACK:06d}.jpg"), np.zeros_like(rgb))
    # a frame with no valid depth at all
    _png16(res / f"depth{NO_DEPTH:06d}.png", np.zeros_like(d))
    # a depth PNG cut short (a full disk), a colour JPEG overwritten with garbage
    p = res / f"depth{TRUNCATED:06d}.png"
    p.write_bytes(p.read_bytes()[:200])
    (res / f"frame{CORRUPT_RGB:06d}.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    return data


def test_run_skips_bad_frames_with_one_warning_each(bad_sequence, tmp_path, capsys, one_thread):
    from cli.main import main
    from mcnd.data import open_sequence
    from mcnd.eval.trajectory import Trajectory, ate, read_trajectory

    out = tmp_path / "run"
    assert main(["run", "--data", str(bad_sequence), "--out", str(out), "--quiet"] + CHEAP) == 0
    warnings = [l for l in capsys.readouterr().err.splitlines() if l.startswith("warning:")]
    assert len(warnings) == 4, warnings
    by_frame = {int(l.split("frame ")[1].split()[0].rstrip(":")): l for l in warnings}
    assert sorted(by_frame) == [BLACK, NO_DEPTH, TRUNCATED, CORRUPT_RGB]
    assert "blank" in by_frame[BLACK] and f"frame{BLACK:06d}.jpg" in by_frame[BLACK]
    assert "0.0% of the depth pixels are valid" in by_frame[NO_DEPTH]
    assert f"depth{TRUNCATED:06d}.png" in by_frame[TRUNCATED]
    assert "cannot be decoded" in by_frame[TRUNCATED]
    assert f"frame{CORRUPT_RGB:06d}.jpg" in by_frame[CORRUPT_RGB]
    # everything is written for the 20 frames used (the one with holes is tracked)
    for name in ("mesh.ply", "traj.txt", "kf_traj.txt", "report.json", "checkpoint/versions.json"):
        assert (out / name).exists(), name
    import json

    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 20 and rep["frames_skipped"] == {"unreadable": 2, "unusable": 2}
    est = read_trajectory(out / "traj.txt")
    seq = open_sequence(bad_sequence)
    used = [i for i in range(len(seq)) if i not in by_frame]
    stamps = np.array([seq.files(i).timestamp for i in used])
    np.testing.assert_allclose(est.timestamps, stamps, atol=1e-4)
    gt = Trajectory(np.stack([seq.files(i).pose for i in used]), stamps)
    assert ate(est, gt).rmse_cm < 3.0  # tracking went on across the gaps


def test_a_sequence_with_no_usable_frame_is_one_error(synth_scene, tmp_path, capsys):
    from cli.main import main

    src = synth_scene(agents=1, frames=24, width=160, height=120, noise="kinect", seed=2)
    data = tmp_path / "seq"
    shutil.copytree(src / "agent1", data)
    for p in (data / "results").glob("depth*.png"):
        p.write_bytes(b"")
    rc = main(["run", "--data", str(data), "--out", str(tmp_path / "run"), "--quiet"] + CHEAP)
    err = capsys.readouterr().err
    assert rc == 2 and "no usable frame: all 24 frames were skipped" in err
    assert "Traceback" not in err
