"""On a tiny synthetic scene the mapper lowers its loss and its mesh lies near the GT mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mcnd.agent.checkpoint import load_checkpoint
from mcnd.agent.pipeline import GTPoseSource, KeyframeRule, Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.data import open_sequence
from mcnd.eval.recon import evaluate_mesh
from mcnd.types import Frame, Intrinsics


def test_gt_pose_source_keyframes_every_k_and_on_motion():
    src = GTPoseSource(KeyframeRule(every=3, translation_m=0.5, rotation_deg=90))
    from mcnd.types import Frame

    kfs = []
    for i in range(7):
        T = np.eye(4)
        T[0, 3] = 0.0 if i < 5 else 1.0  # a jump at frame 5
        r = src.track(Frame(i, i / 30, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2)), T))
        kfs.append(r.keyframe_id)
    assert kfs == [0, None, None, 1, None, 2, None]
    assert src.trajectory().shape == (7, 4, 4) and sorted(src.keyframe_poses()) == [0, 1, 2]


def test_mapper_lowers_loss_and_mesh_near_gt(tiny_scene, tmp_path, one_thread):
    torch.manual_seed(0)
    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config(
        "cpu",
        overrides=[
            "mapping.first_iters=80",
            "mapping.iters=10",
            "mapping.kf_every=4",
            "mapping.mesh_voxel_m=0.03",
            "mapping.rays=768",
        ],
    )
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    versions = []
    for i in range(len(seq)):
        r = pipe.step(seq.frame(i))
        versions.append(pipe.field_version())
        assert r.index == i and r.pose.shape == (4, 4)
    log = pipe.kf_log
    assert len(log) >= 5 and versions == sorted(versions) and versions[-1] == len(log)
    assert log[-1]["loss"] < 0.5 * log[0]["loss_first"]
    pipe.write_outputs(tmp_path / "run")
    for name in ("mesh.ply", "traj.txt", "kf_traj.txt", "report.json", "checkpoint/field.npz"):
        assert (tmp_path / "run" / name).exists(), name
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    assert rep["keyframes"] == len(log) and rep["psnr_db"] > 15 and rep["map_size_mb"] > 0
    assert len((tmp_path / "run" / "traj.txt").read_text().splitlines()) == len(seq)
    res = evaluate_mesh(
        tmp_path / "run" / "mesh.ply",
        tiny_scene / "mesh.ply",
        points=50_000,
        cameras=(seq.intrinsics, seq.gt_poses()),
    )
    assert res.accuracy_cm < 4.0 and res.completion_cm < 5.0 and res.completion_ratio_pct > 80
    # the checkpoint round-trips into a fresh pipeline with the same field
    state, kfs, ver = load_checkpoint(tmp_path / "run" / "checkpoint")
    assert ver["field_version"] == pipe.field_version() and len(kfs["ids"]) == len(log)
    other = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    other.load_field_state(state)
    x = torch.tensor(np.asarray(pipe.chain.boxes[0].centre, np.float32)[None])
    torch.testing.assert_close(other.chain.query(x).sdf, pipe.chain.query(x).sdf)


def test_cli_run_writes_run_folder(tiny_scene, tmp_path, one_thread):
    from cli.main import main

    out = tmp_path / "run"
    rc = main(
        [
            "run",
            "--data",
            str(tiny_scene / "agent1"),
            "--gt-poses",
            "--out",
            str(out),
            "--max-frames",
            "8",
            "--quiet",
            "--set",
            "mapping.first_iters=5",
            "--set",
            "mapping.iters=2",
            "--set",
            "mapping.rays=256",
            "--set",
            "mapping.mesh_voxel_m=0.05",
        ]
    )
    assert rc == 0
    for name in (
        "config.toml",
        "mesh.ply",
        "traj.txt",
        "kf_traj.txt",
        "report.json",
        "checkpoint/versions.json",
    ):
        assert (out / name).exists(), name
    assert list((out / "renders").glob("kf*.png"))
    from mcnd.config import load_config

    assert load_config(path=out / "config.toml").mapping.iters == 2


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--set", "mapping.nope=1"], "unknown config key"),
        (["--set", "field.bounds=1,2,3"], "field.bounds"),
        (["--set", "mapping.device=tpu"], "mapping.device"),
        (["--threads", "-1"], "--threads"),
        (["--set", "mapping.threads=-2"], "mapping.threads"),
    ],
)
def test_cli_run_bad_input_is_one_line_exit_2(tiny_scene, tmp_path, capsys, extra, needle):
    from cli.main import main

    rc = main(
        [
            "run",
            "--data",
            str(tiny_scene / "agent1"),
            "--gt-poses",
            "--out",
            str(tmp_path / "r"),
            "--max-frames",
            "8",
            "--quiet",
            *extra,
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and needle in err and len(err.splitlines()) == 1


def test_cli_run_missing_data(tmp_path, capsys):
    from cli.main import main

    rc = main(
        ["run", "--data", str(tmp_path / "nothing"), "--gt-poses", "--out", str(tmp_path / "r")]
    )
    assert rc == 2 and capsys.readouterr().err.startswith("error:")


class _ScriptedSource:
    """A PoseSource that replays GT poses and, at one frame, revises keyframe 0's pose."""

    def __init__(self, revise_at: int, revised: np.ndarray):
        self.inner = GTPoseSource(KeyframeRule(every=2, translation_m=10, rotation_deg=180))
        self.revise_at, self.revised = revise_at, revised

    def track(self, frame):
        r = self.inner.track(frame)
        if frame.index == self.revise_at:
            r.updated_keyframes = {0: self.revised}
        return r

    def trajectory(self):
        return self.inner.trajectory()

    def keyframe_poses(self):
        return self.inner.keyframe_poses()


def test_tracker_keyframe_updates_and_mapping_ba(tiny_scene, one_thread):
    # seeded: the field's initial weights come from torch's global generator, and with an
    # untrained field the BA's pose moves depend on them (at pose_lr 0.01 the largest move
    # ranged 2.4-9.3 cm over 12 seeds, so the test passed or failed with whatever ran
    # before it; at 0.003: 0.8-4.0 cm)
    torch.manual_seed(0)
    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config(
        "cpu",
        overrides=[
            "mapping.first_iters=5",
            "mapping.iters=3",
            "mapping.rays=256",
            "mapping.optimize_poses=true",
            "mapping.pose_lr=0.003",
        ],
    )
    revised = seq.frame(0).pose.copy()
    revised[:3, 3] += 0.01
    pipe = Pipeline.from_config(cfg, seq.intrinsics, _ScriptedSource(3, revised))
    results = [pipe.step(seq.frame(i)) for i in range(7)]
    kf = pipe.keyframe_poses()
    assert sorted(kf) == [0, 1, 2, 3]
    np.testing.assert_allclose(kf[0], revised)  # the tracker's revision reached the database
    refined = [r.refined_keyframes for r in results if r.refined_keyframes]
    assert refined and all(0 not in r for r in refined)  # BA moves all but the anchor
    moved = max(np.abs(kf[k] - seq.frame(2 * k).pose).max() for k in (1, 2))
    assert 0 < moved < 0.05
    for T in kf.values():
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


def test_camera_leaving_the_box_starts_a_new_submap(one_thread):
    """A camera sliding 3 m along a wall outgrows its first box: new boxes hold what it sees."""
    from mcnd.types import Frame, Intrinsics

    intr = Intrinsics(32, 24, 24.0, 24.0, 15.5, 11.5)
    cfg = load_config(
        "cpu",
        overrides=[
            "field.submap_half_extent_m=0.6",
            "field.bound_margin_m=0.2",
            "mapping.first_iters=20",
            "mapping.iters=2",
            "mapping.rays=128",
            "mapping.kf_every=2",
            "mapping.mesh_voxel_m=0.05",
        ],
    )
    pipe = Pipeline.from_config(cfg, intr, make_pose_source(cfg, intr, True))
    u = np.arange(32)[None, :].repeat(24, 0)
    subs = []
    for i in range(16):
        T = np.eye(4)
        T[0, 3] = 0.2 * i
        rgb = np.stack([((u + 4 * i) % 8 * 30).astype(np.uint8)] * 3, -1)
        r = pipe.step(Frame(i, i / 30, rgb, np.full((24, 32), 1.0, np.float32), T))
        subs.append(r.submap)
    assert 2 <= len(pipe.chain) <= 8 and subs == sorted(subs) and len(set(subs)) >= 2
    for k, box in enumerate(pipe.chain.boxes):  # each submap's camera positions lie in its box
        for i, s in enumerate(subs):
            if s == k:
                assert box.contains(np.array([0.2 * i, 0, 0]), shrink=0.0)
    state = pipe.field_state()
    assert {n.split(".")[0] for n in state if n.startswith("submap")} == {
        f"submap{k}" for k in range(len(pipe.chain))
    }
    assert len(pipe.extract_mesh().vertices) > 0


def test_mapping_rule_thins_dense_tracker_keyframes():
    """Every frame a tracker keyframe: all enter the store, the field is optimised every 3rd."""

    class EveryFrameKeyframe:
        def __init__(self):
            self.inner = GTPoseSource(KeyframeRule(every=1, translation_m=10, rotation_deg=180))

        def track(self, frame):
            return self.inner.track(frame)

        def trajectory(self):
            return self.inner.trajectory()

        def keyframe_poses(self):
            return self.inner.keyframe_poses()

    cfg = load_config(
        "cpu",
        overrides=[
            "mapping.first_iters=2",
            "mapping.iters=1",
            "mapping.rays=64",
            "mapping.kf_every=3",
            "mapping.kf_translation_m=10",
            "mapping.kf_rotation_deg=180",
        ],
    )
    frames = [
        Frame(
            i,
            i / 30,
            np.full((12, 16, 3), 128, np.uint8),
            np.full((12, 16), 2.0, np.float32),
            np.eye(4),
        )
        for i in range(7)
    ]
    intr = Intrinsics(16, 12, 14.0, 14.0, 7.5, 5.5)
    pipe = Pipeline.from_config(cfg, intr, EveryFrameKeyframe())
    steps = [pipe.step(f) for f in frames]
    assert all(s.keyframe_id is not None for s in steps)
    assert len(pipe.keyframe_poses()) == 7
    assert [s.map_iters > 0 for s in steps] == [True, False, False, True, False, False, True]
    assert pipe.field_version() == 3


def test_same_input_same_map(tiny_scene, one_thread):
    """Same input, same map: field init (seeded by submap index) and ray jitter (the
    mapper's generator) draw generators of their own: two runs agree."""
    from mcnd.agent.pipeline import setup_torch

    seq = open_sequence(tiny_scene / "agent1", max_frames=2)
    cfg = load_config("cpu", overrides=["mapping.first_iters=3", "mapping.rays=128"])

    def run():
        setup_torch(1)
        pipe = Pipeline.from_config(
            cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True)
        )
        for i in range(len(seq)):
            pipe.step(seq.frame(i))
        return pipe.field_state()

    a, b = run(), run()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
