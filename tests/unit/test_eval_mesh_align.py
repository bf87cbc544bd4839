"""`mcnd eval mesh --align EST:GT`: a map in a SLAM frame is scored after the trajectory's
SE(3) alignment, as the ATE is."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d

from cli.main import main
from mcnd.eval.trajectory import write_tum


def test_align_brings_a_slam_frame_map_onto_the_gt(tmp_path):
    gt_mesh = o3d.geometry.TriangleMesh.create_box(2.0, 1.5, 1.0)
    o3d.io.write_triangle_mesh(str(tmp_path / "gt.ply"), gt_mesh)
    # the SLAM frame: the GT frame moved by T (its first camera at the origin)
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, -s, 0, 0.4], [s, c, 0, -1.2], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    rec = o3d.geometry.TriangleMesh(gt_mesh)
    rec.transform(np.linalg.inv(T))
    o3d.io.write_triangle_mesh(str(tmp_path / "rec.ply"), rec)
    gt = np.tile(np.eye(4), (20, 1, 1))
    gt[:, :3, 3] = np.stack(
        [np.linspace(0.2, 1.8, 20), 0.7 + 0.3 * np.sin(np.arange(20)), np.full(20, 0.5)], 1
    )
    write_tum(tmp_path / "gt.txt", gt, np.arange(20) / 30)
    write_tum(tmp_path / "est.txt", np.linalg.inv(T)[None] @ gt, np.arange(20) / 30)
    base = [
        "eval",
        "mesh",
        str(tmp_path / "rec.ply"),
        str(tmp_path / "gt.ply"),
        "--points",
        "20000",
    ]
    assert main([*base, "--json", str(tmp_path / "raw.json")]) == 0
    assert json.loads((tmp_path / "raw.json").read_text())["accuracy_cm"] > 20
    est_gt = f"{tmp_path / 'est.txt'}:{tmp_path / 'gt.txt'}"
    assert main([*base, "--align", est_gt, "--json", str(tmp_path / "al.json")]) == 0
    r = json.loads((tmp_path / "al.json").read_text())
    assert r["accuracy_cm"] < 2.0 and r["completion_ratio_pct"] > 99  # the sampling floor
    assert main([*base, "--align", "only-one-file"]) == 2
