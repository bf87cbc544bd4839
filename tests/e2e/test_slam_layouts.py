"""`mcnd run` without --gt-poses (tracking + mapping) on each loader's layout."""

from __future__ import annotations

import numpy as np
import pytest

CHEAP = [
    "--set", "mapping.first_iters=5",
    "--set", "mapping.iters=2",
    "--set", "mapping.rays=256",
    "--set", "mapping.mesh_voxel_m=0.05",
]  # fmt: skip


@pytest.mark.parametrize("layout", ["replica", "tum", "scannet"])
def test_full_slam_run_on_every_layout(synth_scene, tmp_path, layout, one_thread):
    from data_fixtures import write_scannet

    from cli.main import main
    from mcnd.data import open_sequence
    from mcnd.data.tum import write_tum_sequence
    from mcnd.eval.trajectory import Trajectory, ate, read_trajectory

    src = synth_scene(agents=1, frames=24, width=160, height=120, noise="kinect", seed=2)
    seq = open_sequence(src / "agent1")
    if layout == "tum":
        data = write_tum_sequence(seq, tmp_path / "tum")
    elif layout == "scannet":
        frames = [seq.frame(i) for i in range(len(seq))]
        data = write_scannet(tmp_path / "scannet", frames, seq.intrinsics, colour_scale=2)
    else:
        data = src / "agent1"
    seq = open_sequence(data)
    assert seq.layout == layout and len(seq) == 24
    out = tmp_path / "run"
    assert main(["run", "--data", str(data), "--out", str(out), "--quiet"] + CHEAP) == 0
    for name in ("mesh.ply", "traj.txt", "kf_traj.txt", "report.json", "checkpoint/versions.json"):
        assert (out / name).exists(), name
    est = read_trajectory(out / "traj.txt")
    assert len(est) == 24
    frames = [seq.frame(i) for i in range(len(seq))]
    gt = Trajectory(np.stack([f.pose for f in frames]), np.array([f.timestamp for f in frames]))
    np.testing.assert_allclose(est.timestamps, gt.timestamps, atol=1e-4)
    assert ate(est, gt).rmse_cm < 2.0
    assert len(read_trajectory(out / "kf_traj.txt")) >= 3
