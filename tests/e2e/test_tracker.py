"""The tracker follows a short synthetic RGB-D sequence (kinect noise) end to end."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mcnd.config import TrackingConfig
from mcnd.data import open_sequence
from mcnd.eval.trajectory import Trajectory, ate
from mcnd.tracking.tracker import make_tracker


def test_tracker_follows_short_synthetic_sequence(synth_scene):
    root = synth_scene(agents=1, frames=40, width=320, height=240, noise="kinect", seed=3)
    seq = open_sequence(root / "agent1")
    tracker = make_tracker(TrackingConfig(), seq.intrinsics)
    frames = [seq.frame(i) for i in range(len(seq))]
    results = [tracker.track(f) for f in frames]
    # the first frame is keyframe 0, the tracker's origin (identity), tracked ok
    assert results[0].keyframe_id == 0
    np.testing.assert_allclose(results[0].pose, np.eye(4), atol=1e-12)
    assert all(r.state == "ok" for r in results), [r.state for r in results]
    assert tracker.stats.ok == len(frames) and tracker.stats.lost == 0
    kf_ids = [r.keyframe_id for r in results if r.is_keyframe]
    assert kf_ids == list(range(len(kf_ids))) and len(kf_ids) >= 3
    assert any(r.updated_keyframes for r in results[1:])
    traj = tracker.trajectory()
    assert traj.shape == (len(frames), 4, 4)
    kfp = tracker.keyframe_poses()
    assert sorted(kfp) == kf_ids
    # re-anchoring: each keyframe's own trajectory entry is its current keyframe pose
    for k, fi in tracker.keyframe_frame_indices().items():
        np.testing.assert_allclose(traj[fi], kfp[k], atol=1e-9)
    gt = np.stack([f.pose for f in frames])
    res = ate(Trajectory(traj), Trajectory(gt))
    assert res.rmse_cm < 2.0
    assert res.max_cm < 4.0
    # init="gt" starts at the first GT pose; the SE(3)-aligned ATE is the same
    gt_start = make_tracker(TrackingConfig(init="gt"), seq.intrinsics)
    first = gt_start.track(frames[0])
    np.testing.assert_allclose(first.pose, frames[0].pose, atol=1e-9)
    for f in frames[1:]:
        gt_start.track(f)
    res_gt = ate(Trajectory(gt_start.trajectory()), Trajectory(gt))
    assert abs(res_gt.rmse_cm - res.rmse_cm) < 0.05, (res_gt.rmse_cm, res.rmse_cm)


@pytest.mark.parametrize("fps", [None, 30.0])
def test_tracker_holds_a_fast_camera(synth_scene, fps):
    """Every 6th frame of the room tour: 5.7 cm and 5.8 degrees a frame on average, up to
    9 cm / 9 degrees. The motion-only solve must converge from the constant-velocity
    prediction (with 4 Gauss-Newton steps it did not: 14 weak frames, ATE 1.3 cm, max 6 cm).
    fps 30: the same frames stamped 1/30 s apart, a pan of up to 270 degrees a second, which
    a hand-held camera does (the bound was 180 deg/s: the right flow poses were refused)."""
    root = synth_scene(agents=1, frames=180, width=160, height=120, noise="kinect", seed=5)
    seq = open_sequence(root / "agent1")
    frames = [seq.frame(i) for i in range(0, len(seq), 6)]
    if fps is not None:
        frames = [dataclasses.replace(f, timestamp=i / fps) for i, f in enumerate(frames)]
    tracker = make_tracker(TrackingConfig(), seq.intrinsics)
    states = [tracker.track(f).state for f in frames]
    assert states.count("ok") == len(frames), states
    res = ate(Trajectory(tracker.trajectory()), Trajectory(np.stack([f.pose for f in frames])))
    assert res.rmse_cm < 0.5 and res.max_cm < 1.0, (res.rmse_cm, res.max_cm)


def test_loop_closure_removes_the_drift_of_a_loop(synth_scene):
    """Once around the room (--path loop): the start is seen again only at the end; the
    loop edge to keyframe 0 triggers the global solve, which closes the loop. With the
    default depth term the odometry drifts only ~0.4 cm over this loop (origin-aligned;
    loop closure: 0.31); the drift the loop removes is measured on an odometry without
    the depth term (1.4 cm -> 0.6 cm)."""
    root = synth_scene(
        agents=1, frames=200, width=160, height=120, noise="kinect", seed=3, path="loop"
    )
    seq = open_sequence(root / "agent1")
    frames = [seq.frame(i) for i in range(len(seq))]
    gt = Trajectory(np.stack([f.pose for f in frames]))

    def run(loop_closure: bool, geo_weight: float = TrackingConfig.geo_weight):
        cfg = TrackingConfig(loop_closure=loop_closure, geo_weight=geo_weight)
        tracker = make_tracker(cfg, seq.intrinsics)
        results = [tracker.track(f) for f in frames]
        traj = tracker.trajectory()
        drift = ate(Trajectory(traj), gt, align="origin").rmse_cm
        # memory: only the window's keyframes hold their derived (photometric, depth-term)
        # images; keyframes joined to a window BA by loop edges held their depth image for
        # the rest of the run (~0.5 MB a keyframe at 160x120 in a 600-frame soak)
        held = [
            n
            for n, kf in enumerate(tracker.kfs[: -tracker.window])
            if kf.photo is not None and (kf.photo.image is not None or kf.photo.geo is not None)
        ]
        assert not held, held
        return tracker.stats, results, drift, ate(Trajectory(traj), gt).rmse_cm

    stats, results, drift, rmse = run(True)
    stats0, _, drift0, rmse0 = run(False)
    assert stats0.global_solves == 0 and stats0.loop_edges == 0
    assert stats.global_solves >= 1 and stats.loop_closures >= 1
    # the loop is closed between the last keyframes and the first ones
    assert any(h < 5 and k > stats.keyframes - 15 for h, k, _, _ in stats.loop_log)
    closing = [r for r in results if r.loop_closed]
    assert closing and all(r.updated_keyframes for r in closing)
    assert drift < 0.9 * drift0, (drift, drift0)
    assert rmse <= 1.05 * rmse0 and rmse < 1.0, (rmse, rmse0)
    _, _, drift, rmse = run(True, geo_weight=0.0)  # an odometry that drifts more
    _, _, drift0, rmse0 = run(False, geo_weight=0.0)
    assert drift < 0.7 * drift0, (drift, drift0)
    assert rmse <= 1.05 * rmse0 and rmse < 1.0, (rmse, rmse0)


def test_pipeline_maps_only_ok_frames_and_reports_the_states(tiny_scene, one_thread):
    """A weak or lost frame trains nothing, adds no keyframe and no submap, even when
    its pose is far out (a new submap would be due); report.json counts the states."""
    from mcnd.agent.pipeline import GTPoseSource, KeyframeRule, Pipeline
    from mcnd.config import load_config

    class Flagged(GTPoseSource):
        """GT poses with frames 6..9 flagged (weak, weak, lost, lost) and moved 5 m away."""

        def track(self, frame):
            r = super().track(frame)
            if 6 <= frame.index <= 9:
                r.state = "weak" if frame.index < 8 else "lost"
                r.pose = r.pose.copy()
                r.pose[0, 3] += 5.0
            return r

    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config("cpu", overrides=["mapping.first_iters=3", "mapping.iters=1"])
    cfg.mapping.rays = 64
    pipe = Pipeline.from_config(
        cfg, seq.intrinsics, Flagged(KeyframeRule(every=1, translation_m=9, rotation_deg=360))
    )
    steps = [pipe.step(seq.frame(i)) for i in range(12)]
    assert [s.track_state for s in steps[5:11]] == ["ok", "weak", "weak", "lost", "lost", "ok"]
    for s in steps[6:10]:
        assert s.keyframe_id is None and s.map_iters == 0 and s.loss is None
    assert all(s.keyframe_id is not None for s in steps[:6] + steps[10:])
    assert len(pipe.chain) == 1  # the far-off flagged poses made no submap
    assert pipe.store.slot_of(6) is None and pipe.store.slot_of(9) is None
    rep = pipe.report()["tracking"]
    assert (rep["ok"], rep["weak"], rep["lost"]) == (8, 2, 2)
    assert rep["not_ok"] == [[6, 7, "weak"], [8, 9, "lost"]]
