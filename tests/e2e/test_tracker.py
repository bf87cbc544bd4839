"""The tracker follows a short synthetic RGB-D sequence (kinect noise) end to end."""

from __future__ import annotations

import numpy as np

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
    # the first frame is keyframe 0, anchored at its GT pose
    assert results[0].keyframe_id == 0
    np.testing.assert_allclose(results[0].pose, frames[0].pose, atol=1e-9)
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


def test_loop_closure_removes_the_drift_of_a_loop(synth_scene):
    """Once around the room (--path loop): the start is seen again only at the end; the
    loop edge to keyframe 0 triggers the global solve, which closes the loop."""
    root = synth_scene(
        agents=1, frames=200, width=160, height=120, noise="kinect", seed=3, path="loop"
    )
    seq = open_sequence(root / "agent1")
    frames = [seq.frame(i) for i in range(len(seq))]
    gt = Trajectory(np.stack([f.pose for f in frames]))

    def run(loop_closure: bool):
        tracker = make_tracker(TrackingConfig(loop_closure=loop_closure), seq.intrinsics)
        results = [tracker.track(f) for f in frames]
        traj = tracker.trajectory()
        drift = ate(Trajectory(traj), gt, align="origin").rmse_cm
        return tracker.stats, results, drift, ate(Trajectory(traj), gt).rmse_cm

    stats, results, drift, rmse = run(True)
    stats0, _, drift0, rmse0 = run(False)
    assert stats0.global_solves == 0 and stats0.loop_edges == 0
    assert stats.global_solves >= 1 and stats.loop_closures >= 1
    # the loop is closed between the last keyframes and the first ones
    assert any(h < 5 and k > stats.keyframes - 15 for h, k, _, _ in stats.loop_log)
    closing = [r for r in results if r.loop_closed]
    assert closing and all(r.updated_keyframes for r in closing)
    assert drift < 0.7 * drift0, (drift, drift0)
    assert rmse <= 1.05 * rmse0 and rmse < 1.0, (rmse, rmse0)
