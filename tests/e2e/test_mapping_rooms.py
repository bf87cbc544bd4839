"""Mapping off the project's own rooms and speeds: a room larger than one submap box with
a path that looks at every wall, and a fast camera; both against Open3D TSDF fusion of
the same frames (GT poses)."""

from __future__ import annotations

import numpy as np

from mcnd.agent.pipeline import Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.data import open_sequence
from mcnd.eval.recon import evaluate_mesh
from mcnd.mesh.tsdf import tsdf_fusion


def _map(seq, overrides: list[str]) -> Pipeline:
    cfg = load_config("cpu", overrides=overrides)
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    for i in range(len(seq)):
        pipe.step(seq.frame(i))
    return pipe


def _score(mesh_path, scene, seq, points=100_000):
    return evaluate_mesh(
        mesh_path, scene / "mesh.ply", points=points, cameras=(seq.intrinsics, seq.gt_poses())
    )


def _tsdf(seq, path, voxel=0.02):
    import open3d as o3d

    frames = ((f.rgb, f.depth, f.pose) for f in (seq.frame(i) for i in range(len(seq))))
    mesh, _ = tsdf_fusion(frames, seq.intrinsics, voxel)
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def test_room_larger_than_one_box_completes_like_tsdf(synth_scene, tmp_path, one_thread):
    """Once around a 4 x 3.2 x 2.8 m room (every wall seen) with boxes of at most 2.5 m:
    several submaps, and the completion ratio within a few points of TSDF's on the same
    frames. (With 2 m boxes the 2.8 m height alone needs two layers, and 16 submaps do
    not hold the room however they are laid out.)"""
    scene = synth_scene(
        agents=1, frames=240, width=64, height=48, room_m=(4.0, 3.2), path="loop", seed=3
    )
    seq = open_sequence(scene / "agent1")
    pipe = _map(
        seq,
        [
            "field.submap_half_extent_m=1.0",
            "field.submap_max_extent_m=2.5",
            "field.hash_levels=6",
            "field.hash_log2_size=13",
            "field.hash_color_levels=4",
            "field.hash_color_log2_size=12",
            "field.triplane_channels=8",
            "mapping.kf_pixel_stride=2",
            "mapping.kf_every=0",
            "mapping.kf_translation_m=0.3",
            "mapping.kf_rotation_deg=20",
            "mapping.first_iters=40",
            "mapping.iters=8",
            "mapping.rays=384",
            "mapping.mesh_voxel_m=0.03",
        ],
    )
    assert len(pipe.chain) >= 3
    lo = np.min([b.lo for b in pipe.chain.boxes], 0)
    hi = np.max([b.hi for b in pipe.chain.boxes], 0)
    assert np.all(hi[:2] - lo[:2] >= [3.9, 3.1])  # the boxes reach every wall
    pipe.extract_mesh().write_ply(tmp_path / "mcnd.ply")
    ours = _score(tmp_path / "mcnd.ply", scene, seq)
    peer = _score(_tsdf(seq, tmp_path / "tsdf.ply", 0.03), scene, seq)
    print(f"\nroom > box: {len(pipe.chain)} submaps; mcnd {ours}; TSDF {peer}")
    assert ours.completion_ratio_pct >= peer.completion_ratio_pct - 5, (ours, peer)


def test_fast_camera_maps_within_2cm(synth_scene, tmp_path, one_thread):
    """3.5 cm a frame through a 4 x 3.2 m room, GT poses: Acc and Comp within 2 cm."""
    scene = synth_scene(
        agents=1, frames=75, width=160, height=120, room_m=(4.0, 3.2), speed_cm=3.5, seed=2
    )
    seq = open_sequence(scene / "agent1")
    steps = np.linalg.norm(np.diff(np.stack(seq.gt_poses())[:, :3, 3], axis=0), axis=1)
    assert steps.mean() >= 0.03
    pipe = _map(seq, ["mapping.rays=512"])
    pipe.extract_mesh().write_ply(tmp_path / "mcnd.ply")
    ours = _score(tmp_path / "mcnd.ply", scene, seq)
    print(f"\nfast camera {steps.mean() * 100:.2f} cm/frame: mcnd {ours}")
    assert ours.accuracy_cm <= 2.0 and ours.completion_cm <= 2.0, ours
    assert ours.completion_ratio_pct >= 95, ours
