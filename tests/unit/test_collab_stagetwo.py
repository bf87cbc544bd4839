"""Stage two of registration (mcnd/collab/stagetwo.py): own keyframes bent to the anchors."""

from __future__ import annotations

import numpy as np

from mcnd.collab.stagetwo import (
    Anchor,
    StageTwoParams,
    anchors_from_edges,
    bend_to_anchors,
    interpolate_corrections,
)
from mcnd.geometry.se3 import exp_np


def _path(n: int) -> np.ndarray:
    """GT camera -> global poses: a 2 m arc, the camera turning 60 degrees."""
    out = []
    for i in range(n):
        s = i / (n - 1)
        T = exp_np(np.array([2.0 * s, 0.3 * np.sin(3 * s), 0.0, 0.0, np.deg2rad(60) * s, 0.0]))
        out.append(T)
    return np.stack(out)


def _drift(P: np.ndarray, deg_per_frame: float, m_per_frame: float) -> np.ndarray:
    """The tracker's estimate in its own frame (first camera = identity), with a yaw and
    a forward drift growing frame by frame."""
    rel = [np.linalg.inv(P[i - 1]) @ P[i] for i in range(1, len(P))]
    est = [np.eye(4)]
    d = exp_np(np.array([m_per_frame, 0, 0, 0, np.deg2rad(deg_per_frame), 0]))
    for r in rel:
        est.append(est[-1] @ r @ d)
    return np.stack(est)


def _err(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    return np.linalg.norm(P[:, :3, 3] - Q[:, :3, 3], axis=1)


def test_bends_a_drifting_trajectory_to_anchors_at_both_ends():
    rng = np.random.default_rng(0)
    gt = _path(60)
    est = _drift(gt, 0.05, 0.0005)
    G = gt[0]  # stage one: the rigid move that the first meeting gives
    kfs = np.arange(0, 60, 3)
    anchors = []
    for f in (0, 3, 54, 57):  # met the peer at the start and at the end
        T = gt[f].copy()
        T[:3, 3] += rng.normal(0, 0.003, 3)
        anchors.append(Anchor(f, T))
    rigid = G[None] @ est
    res = bend_to_anchors(est, G, kfs, anchors, StageTwoParams())
    assert res.anchors == 4
    e_rigid, e_bent = _err(rigid, gt), _err(res.poses, gt)
    assert e_rigid.max() > 0.05  # the drift is real: > 5 cm at the end
    assert e_bent.max() < 0.35 * e_rigid.max()
    assert np.sqrt((e_bent**2).mean()) < 0.35 * np.sqrt((e_rigid**2).mean())
    assert res.anchor_after_m < 0.5 * res.anchor_before_m
    # non-keyframes follow: frame-to-frame motion stays smooth (no step at keyframes)
    steps = np.linalg.norm(np.diff(res.poses[:, :3, 3], axis=0), axis=1)
    true = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    assert np.abs(steps - true).max() < 0.01


def test_without_anchors_it_is_the_rigid_move():
    gt = _path(20)
    est = _drift(gt, 0.05, 0.0)
    G = exp_np(np.array([0.3, -0.2, 0.1, 0.1, 0.2, -0.3]))
    res = bend_to_anchors(est, G, np.arange(0, 20, 2), [], StageTwoParams())
    assert res.anchors == 0 and res.moved_max_m == 0.0
    np.testing.assert_allclose(res.poses, G[None] @ est, atol=1e-12)
    # an anchor on a frame that is no keyframe is not used
    res = bend_to_anchors(est, G, np.arange(0, 20, 2), [Anchor(3, gt[3])], StageTwoParams())
    assert res.anchors == 0


def test_one_wrong_anchor_does_not_bend_the_trajectory():
    gt = _path(40)
    est = _drift(gt, 0.0, 0.0)  # no drift: the rigid move is right
    kfs = np.arange(0, 40, 2)
    anchors = [Anchor(f, gt[f]) for f in (0, 10, 20, 30, 38)]
    bad = gt[20].copy()
    bad[:3, 3] += [0.3, 0.0, 0.0]  # a wrong edge, 30 cm off
    anchors.append(Anchor(20, bad))
    res = bend_to_anchors(est, gt[0], kfs, anchors, StageTwoParams())
    assert _err(res.poses, gt).max() < 0.01
    # without the kernel the wrong anchor would have pulled it: the kernel is what holds
    res_l2 = bend_to_anchors(est, gt[0], kfs, anchors, StageTwoParams(cauchy_m=1e6, rounds=1))
    assert _err(res_l2.poses, gt).max() > 0.02


def test_corrections_interpolate_between_keyframes():
    C = np.stack([np.eye(4), exp_np(np.array([0.1, 0, 0, 0, 0, np.deg2rad(10)]))])
    out = interpolate_corrections(C, np.array([2, 6]), 9)
    np.testing.assert_allclose(out[:3], np.eye(4)[None].repeat(3, 0), atol=1e-12)  # before, at
    np.testing.assert_allclose(out[6:], C[1][None].repeat(3, 0), atol=1e-12)  # at, after the last
    mid = exp_np(np.array([0.05, 0, 0, 0, 0, np.deg2rad(5)]))
    np.testing.assert_allclose(out[4], mid, atol=1e-9)  # halfway between the two


def test_anchors_from_edges_use_lower_ids_and_skip_outliers():
    rng = np.random.default_rng(1)
    G1 = np.eye(4)
    G2 = exp_np(rng.normal(0, 0.3, 6))  # agent 2's frame -> global
    cam_a = exp_np(rng.normal(0, 0.5, 6))  # agent 1's kf 5, its own frame (= global)
    cam_b_global = cam_a @ exp_np(np.array([0.1, 0, 0, 0, 0.05, 0]))
    P_b = np.linalg.inv(G2) @ cam_b_global  # agent 2's kf 7, its own frame
    T_cam = np.linalg.inv(cam_a) @ cam_b_global  # maps b's camera into a's
    edge = {"a": 1, "kf_a": 5, "b": 2, "kf_b": 7, "T_cam": T_cam.tolist(), "outlier": False}
    peer = {1: {5: cam_a}}
    T_all = {1: G1, 2: G2}
    (anc,) = anchors_from_edges(2, [edge], {7: 21}, peer, T_all)
    assert anc.frame == 21
    np.testing.assert_allclose(anc.T_global, cam_b_global, atol=1e-9)
    # the lower id is the pair's fixed side: agent 1 gets no anchor from this edge
    assert anchors_from_edges(1, [edge], {5: 10}, {2: {7: P_b}}, T_all) == []
    assert anchors_from_edges(2, [{**edge, "outlier": True}], {7: 21}, peer, T_all) == []
    assert anchors_from_edges(2, [edge], {}, peer, T_all) == []  # keyframe not known
    # and the rigid move of agent 2 puts its keyframe exactly on the anchor
    np.testing.assert_allclose(G2 @ P_b, anc.T_global, atol=1e-9)
