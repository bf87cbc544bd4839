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
