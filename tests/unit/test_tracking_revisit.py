"""Revisits: a keyframe decision answered by an older keyframe that already sees the view
(Tracker._revisit), so a camera touring a room stops adding keyframes once it is covered."""

from __future__ import annotations

import dataclasses

import numpy as np


def _track(seq, n: int | None = None, **kw):
    """A tracker (TrackingConfig defaults but kw; keyframes at 4 px, twice the default's
    density, so the 30-frame room has history out of the window) over seq's first n
    frames, no GT in it. -> (tracker, ATE RMSE cm of those frames)."""
    from mcnd.config import TrackingConfig
    from mcnd.eval.trajectory import Trajectory, ate
    from mcnd.tracking.tracker import make_tracker

    n = len(seq) if n is None else n
    tr = make_tracker(TrackingConfig(**{"kf_flow_px": 4.0, **kw}), seq.intrinsics)
    frames = [seq.frame(i) for i in range(n)]
    for f in frames:
        tr.track(dataclasses.replace(f, pose=None))
    gt = np.stack([f.pose for f in frames])
    return tr, ate(Trajectory(tr.trajectory()), Trajectory(gt), "se3", fps=None).rmse_cm


def test_the_way_back_is_tracked_against_the_way_outs_keyframes(tiny_scene, one_thread):
    """The out-and-back room: without revisits the way back adds as many keyframes as the
    way out; with them (the default) its frames take the way out's keyframes as their
    reference, in reverse order, once the window's keyframes (the turn's) are behind,
    and add no more, within a millimetre of the accuracy."""
    from mcnd.data import open_sequence

    seq = open_sequence(tiny_scene / "agent1")
    off, ate_off = _track(seq, revisit_candidates=0)
    on, ate_on = _track(seq)
    assert off.stats.revisits == 0
    refs_off = off.frames.arrays()[0]
    assert (np.diff(refs_off) >= 0).all()  # each frame against the latest keyframe
    assert on.stats.revisits >= 3
    assert len(on.kfs) <= len(off.kfs) - 6, (len(on.kfs), len(off.kfs))
    refs = on.frames.arrays()[0]
    turn = int(np.argmax(refs))  # the farthest keyframe: the way back starts there
    back = refs[turn:]
    assert back[-1] < refs[turn] - 8 and (np.diff(back) <= 0).all(), refs.tolist()
    assert len(on.kfs) == refs[turn] + 1  # none after the turn's
    assert ate_on < 0.5 and ate_off < 0.5 and ate_on < ate_off + 0.1, (ate_on, ate_off)


def test_a_revisit_is_refused_when_the_old_keyframe_disagrees(tiny_scene, one_thread):
    """On the way back, keyframe decision at a frame an older keyframe sees: taken when the
    pose tracked against the reference agrees with the one against that keyframe; refused
    (a new keyframe, the loop closure's case) when the reference's pose is 3 cm off, or
    when the tolerance is below what the two measurements differ by."""
    from mcnd.data import open_sequence
    from mcnd.tracking.recovery import texture_share

    seq = open_sequence(tiny_scene / "agent1")
    full, _ = _track(seq)
    refs = full.frames.arrays()[0]
    t = next(i for i in range(int(np.argmax(refs)) + 1, len(refs)) if refs[i] < refs[i - 1])
    tr, _ = _track(seq, t)  # the state before the frame that took an older keyframe
    f = dataclasses.replace(seq.frame(t), pose=None)
    k = tr._ref
    image = tr.flow.prepare(f.rgb)
    z_s, z_ok = tr._grid_inverse_depth(f.depth)
    ds = tr._small_depth(f.depth)
    photo = tr._photo_frame(f)
    G_cur, _, _ = tr._motion_only(k, image, ds, z_s, z_ok, tr.motion.predict(), photo)
    args = (image, ds, z_s, z_ok, photo, f, texture_share(image.full))
    found = tr._revisit(k, G_cur, *args)
    assert found is not None
    j, G_j, q = found
    assert j == refs[t] and j != k and tr._is_ok(q)
    assert np.linalg.norm(G_j[:3, 3] - G_cur[:3, 3]) < 0.01
    off = G_cur.copy()
    off[1, 3] += 0.03  # the reference's pose 3 cm from what keyframe j measures
    assert tr._revisit(k, off, *args) is None
    tr.revisit_max_shift = (1e-6, 1e-4)
    assert tr._revisit(k, G_cur, *args) is None
    tr.revisit_max_shift, tr.revisit_candidates = (0.01, 1.0), 0
    assert tr._revisit(k, G_cur, *args) is None


def test_the_path_just_come_along_is_no_revisit(tiny_scene, one_thread):
    """On the way out, at a keyframe decision, the window's keyframes (just behind the
    camera) are within the revisit flow limit but are not taken: tracking on against a
    farther view than the new keyframe's would cost accuracy on a path that never comes
    back (bench/tracking.py's once-around row lost it so). Without the window out of the
    candidates, the previous keyframe is taken."""
    from mcnd.data import open_sequence
    from mcnd.tracking.recovery import texture_share

    seq = open_sequence(tiny_scene / "agent1")
    t = 13  # the way out, a keyframe decision due (the previous keyframe within the limit)
    tr, _ = _track(seq, t, revisit_flow=3.0)  # the wider limit: the window's more in reach
    f = dataclasses.replace(seq.frame(t), pose=None)
    k = tr._ref
    assert k == len(tr.kfs) - 1 >= 5
    image = tr.flow.prepare(f.rgb)
    z_s, z_ok = tr._grid_inverse_depth(f.depth)
    ds = tr._small_depth(f.depth)
    photo = tr._photo_frame(f)
    G_cur, f_kc, _ = tr._motion_only(k, image, ds, z_s, z_ok, tr.motion.predict(), photo)
    assert f_kc.mean_flow(tr.grid_np) >= tr.kf_flow_px  # a decision is due
    args = (image, ds, z_s, z_ok, photo, f, texture_share(image.full))
    assert tr._revisit(k, G_cur, *args) is None
    tr._window_ids = lambda kid: [kid]  # the window's keyframes as candidates too
    found = tr._revisit(k, G_cur, *args)
    assert found is not None and found[0] == k - 1, found and found[0]


def test_a_revisit_frame_is_mapped_by_the_rule_but_not_stored(one_thread):
    """The pipeline maps a frame whose keyframe decision an older keyframe answered (the
    tracker's TrackResult.revisit) as it maps a keyframe, under the same mapping rule, and
    keeps it out of the keyframe store (it has no keyframe id: the tracker never refines
    its pose); a frame that is neither is not mapped. The report counts keyframes and
    revisits apart."""
    from data_fixtures import down_pose
    from pipeline_fixtures import INTR

    from mcnd.agent.pipeline import Pipeline
    from mcnd.config import load_config
    from mcnd.types import Frame, TrackResult

    script = [
        TrackResult(pose=down_pose(0.0, 0, 1), keyframe_id=0),
        TrackResult(pose=down_pose(0.4, 0, 1), revisit=0),  # moved: the rule maps it
        TrackResult(pose=down_pose(0.8, 0, 1)),  # moved as much, but no decision
    ]

    class Scripted:
        def track(self, frame):
            return script[frame.index]

    cfg = load_config("cpu", overrides=["mapping.rays=64", "mapping.final_rays=0"])
    pipe = Pipeline.from_config(cfg, INTR, Scripted())
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 128, np.uint8)
    iters = [pipe.step(Frame(i, i / 30, rgb, depth, None)).map_iters for i in range(3)]
    assert iters[0] > 0 and iters[1] > 0 and iters[2] == 0, iters
    assert len(pipe.store) == 1
    assert [(k["kf_id"], k["revisit"]) for k in pipe.kf_log] == [(0, None), (None, 0)]
    rep = pipe.report()
    assert rep["keyframes"] == 1 and rep["revisits_mapped"] == 1
