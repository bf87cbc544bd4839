"""Failure detection and recovery kernels (mcnd.tracking.recovery), on tiny inputs."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.geometry.se3 import exp_np
from mcnd.tracking.recovery import (
    Features,
    MotionModel,
    depth_agreement,
    interpolate_pose,
    match_rigid,
    point_to_plane_information,
    pose_step,
    sample_depth,
    step_within_bound,
    translation_conditioning,
)


def _G(x=0.0, yaw_deg=0.0) -> np.ndarray:
    """w2c of a camera at x (m) on the x axis, turned by yaw about y."""
    return np.linalg.inv(exp_np(np.array([x, 0, 0, 0, np.deg2rad(yaw_deg), 0])))


def test_motion_prediction_is_not_updated_from_a_lost_frame():
    m = MotionModel(_G(0.0), 0.0)
    m.update(_G(0.01), 1 / 30, "ok")
    m.update(_G(0.02), 2 / 30, "ok")  # two ok frames: velocity 1 cm / frame
    before = m.predict().copy()
    assert pose_step(_G(0.02), before)[0] == pytest.approx(0.01, abs=1e-9)
    garbage = _G(13.2, 40.0)  # a runaway estimate, as in the reported failure
    m.update(garbage, 3 / 30, "lost")
    np.testing.assert_array_equal(m.predict(), before)
    np.testing.assert_array_equal(m.base, _G(0.02))
    assert m.stamp == 2 / 30
    # after the loss the next ok frame does not take a velocity from across the gap
    m.update(_G(0.05), 4 / 30, "ok")
    np.testing.assert_allclose(m.velocity, _G(0.01) @ np.linalg.inv(_G(0.0)), atol=1e-12)


def test_a_weak_frame_moves_the_base_but_not_the_velocity():
    m = MotionModel(_G(0.0), 0.0)
    m.update(_G(0.01), 1 / 30, "ok")
    m.update(_G(0.02), 2 / 30, "ok")
    v = m.velocity.copy()
    m.update(_G(0.5), 3 / 30, "weak")  # far off: must not turn into a velocity
    np.testing.assert_array_equal(m.velocity, v)
    np.testing.assert_array_equal(m.base, _G(0.5))
    m.update(_G(0.51), 4 / 30, "ok")  # the first ok frame after weak: no velocity from it
    np.testing.assert_array_equal(m.velocity, v)
    with pytest.raises(ValueError):
        m.update(_G(0.0), 5 / 30, "fine")


def test_speed_bound_scales_with_the_time_between_frames():
    ok, dm, dd = step_within_bound(_G(0.0), _G(0.05), 1 / 30, 2.0, 180.0)
    assert ok and dm == pytest.approx(0.05) and dd == pytest.approx(0.0, abs=1e-6)
    assert not step_within_bound(_G(0.0), _G(7.7), 1 / 30, 2.0, 180.0)[0]  # the 7.7 m jump
    assert step_within_bound(_G(0.0), _G(0.3), 0.2, 2.0, 180.0)[0]  # 30 cm in 0.2 s
    assert not step_within_bound(_G(0.0), _G(0.0, 20.0), 1 / 30, 2.0, 180.0)[0]


def test_depth_agreement_detects_a_wrong_pose():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    v, u = np.mgrid[0:48, 0:64]
    depth = (1.5 + 0.01 * u + 0.3 * (u > 40)).astype(np.float32)  # a slope and a step
    same = depth_agreement(depth, depth, K, np.eye(4))
    assert same.agree == pytest.approx(1.0) and same.overlap == pytest.approx(1.0)
    T = np.eye(4)
    T[2, 3] = 0.2  # 20 cm along the optical axis: the depths disagree
    assert depth_agreement(depth, depth, K, T).agree < 0.2
    assert depth_agreement(np.zeros_like(depth), depth, K, np.eye(4)).n == 0


def test_conditioning_of_a_plane_is_degenerate_and_of_a_corner_is_not():
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)]
    n = np.tile([0.0, 0.0, -1.0], (500, 1))
    assert translation_conditioning(point_to_plane_information(p, n)) < 1e-6
    # three orthogonal planes (a room corner) fix every translation
    q = [p]
    m = [n]
    for ax in (0, 1):
        pts = rng.uniform(-1, 1, (500, 3)) + np.array([0, 0, 2.0])
        pts[:, ax] = 1.0
        nn = np.zeros((500, 3))
        nn[:, ax] = -1.0
        q.append(pts)
        m.append(nn)
    c = translation_conditioning(point_to_plane_information(np.concatenate(q), np.concatenate(m)))
    assert c > 0.1


def test_match_rigid_recovers_a_transform_with_outliers():
    rng = np.random.default_rng(1)
    P = rng.uniform(-1, 1, (80, 3)) + [0, 0, 2]
    T = exp_np(np.array([0.2, -0.1, 0.3, 0.05, 0.3, -0.1]))
    Q = P @ T[:3, :3].T + T[:3, 3]
    Q[:20] += rng.uniform(-0.5, 0.5, (20, 3))  # a quarter wrong matches
    desc = rng.integers(0, 256, (80, 32), dtype=np.uint8)
    m = match_rigid(Features(P, desc), Features(Q, desc), rng=np.random.default_rng(0))
    assert m is not None and m.inliers >= 60
    np.testing.assert_allclose(m.T, T, atol=1e-6)
    assert match_rigid(Features(P[:3], desc[:3]), Features(Q[:3], desc[:3])) is None


def test_interpolate_pose_ends_and_middle():
    a, b = _G(0.0), _G(0.3, 30.0)
    np.testing.assert_allclose(interpolate_pose(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(a, b, 1.0), b, atol=1e-9)
    mid = interpolate_pose(a, b, 0.5)
    assert pose_step(a, mid)[1] == pytest.approx(15.0, abs=1e-6)


def test_sample_depth_denoises_and_keeps_an_edge():
    rng = np.random.default_rng(0)
    clean = np.where(np.arange(40)[None, :] < 20, 1.0, 2.0) * np.ones((30, 40))
    noisy = clean + rng.normal(0, 0.005, clean.shape)
    noisy[10, 5] = 0.0  # a hole
    px = np.array([(u, v) for v in range(3, 27, 3) for u in range(3, 37, 2)])
    at = sample_depth(noisy, px, 0)
    np.testing.assert_array_equal(at, noisy[px[:, 1], px[:, 0]])  # radius 0: the pixel
    med = sample_depth(noisy, px, 2)
    truth = clean[px[:, 1], px[:, 0]]
    assert np.abs(med - truth).std() < 0.5 * np.abs(at - truth).std()  # noise down by 2x+
    assert np.abs(med - truth).max() < 0.01  # no pixel next to the edge takes the far side
    holes = sample_depth(noisy, np.array([[5, 10]]), 2)
    assert holes[0] == 0.0  # a pixel without depth stays without
