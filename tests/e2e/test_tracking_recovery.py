"""The tracker on sequences that break the flow path (mcnd synth perturbations): a
textureless stretch, a stretch without depth, and a cut. It must flag those frames,
never move faster than the physical bound, recover, and keep the ATE small."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.config import TrackingConfig
from mcnd.data import open_sequence
from mcnd.eval.trajectory import Trajectory, ate
from mcnd.tracking.recovery import pose_step
from mcnd.tracking.tracker import make_tracker

SPEC = dict(agents=1, frames=110, width=160, height=120, noise="kinect", seed=3)


def _track(root):
    seq = open_sequence(root / "agent1")
    frames = [seq.frame(i) for i in range(len(seq))]
    cfg = TrackingConfig()
    tracker = make_tracker(cfg, seq.intrinsics)
    results = [tracker.track(f) for f in frames]
    gt = Trajectory(np.stack([f.pose for f in frames]))
    return cfg, frames, results, tracker, ate(Trajectory(tracker.trajectory()), gt)


def _assert_never_faster_than_the_bound(cfg, frames, results):
    """The online poses (what the map would see) move within the speed bound."""
    for a, b, fa, fb in zip(results, results[1:], frames, frames[1:], strict=False):
        if b.relocalised:
            continue  # verified against the map, not a step of the camera
        dm, dd = pose_step(np.linalg.inv(a.pose), np.linalg.inv(b.pose))
        dt = fb.timestamp - fa.timestamp
        assert dm <= cfg.max_speed_m_s * dt + 0.011, (fb.index, dm)
        assert dd <= cfg.max_rot_deg_s * dt + 1.01, (fb.index, dd)


@pytest.mark.parametrize(
    "perturbation", [{"blank": (40, 60)}, {"zero_depth": (40, 60)}], ids=["textureless", "no-depth"]
)
def test_a_broken_stretch_is_flagged_bounded_and_recovered(synth_scene, perturbation, one_thread):
    root = synth_scene(**SPEC, **perturbation)
    cfg, frames, results, tracker, res = _track(root)
    states = [r.state for r in results]
    ((a, b),) = perturbation.values()
    assert all(s != "ok" for s in states[a:b]), states[a:b]  # flagged weak or lost
    assert all(r.keyframe_id is None or r.keyframe_id in tracker._anchors for r in results[a:b])
    assert all(s == "ok" for s in states[: a - 1])
    # recovered within 30 frames of the end of the stretch, and ok from then on
    assert all(s == "ok" for s in states[b + 30 :]), states[b:]
    _assert_never_faster_than_the_bound(cfg, frames, results)
    assert res.rmse_cm < 2.5 and res.max_cm < 8.0, (res.rmse_cm, res.max_cm)


def test_a_cut_is_relocalised(synth_scene, one_thread):
    """40 frames removed (a jump of about 30 cm): the frame after the cut cannot be
    tracked from the prediction, and is relocalised against the keyframes."""
    root = synth_scene(**SPEC, cut=(50, 90))
    cfg, frames, results, tracker, res = _track(root)
    jump = pose_step(np.linalg.inv(frames[49].pose), np.linalg.inv(frames[50].pose))[0]
    assert jump > 0.2, jump
    assert any(r.relocalised for r in results[50:60]), [r.state for r in results[48:60]]
    assert tracker.stats.relocalisations >= 1
    assert all(r.state == "ok" for r in results[60:])
    assert res.rmse_cm < 2.5 and res.max_cm < 8.0, (res.rmse_cm, res.max_cm)
