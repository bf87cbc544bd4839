"""Known-answer tests of Kabsch, RANSAC on 3-D/3-D matches and point-to-plane ICP."""

import numpy as np
import pytest

from mcnd.collab.align import (
    icp_point_to_plane,
    kabsch,
    ransac_rigid,
    rigid_error,
    transform,
)


def random_T(rng, t_scale=1.0):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(size=3) * t_scale
    return T


def test_kabsch_recovers_a_known_motion_exactly():
    rng = np.random.default_rng(0)
    T = random_T(rng)
    src = rng.uniform(-1, 1, (10, 3))
    np.testing.assert_allclose(kabsch(src, transform(T, src)), T, atol=1e-10)
    assert np.isclose(np.linalg.det(kabsch(src, transform(T, src))[:3, :3]), 1.0)


def test_kabsch_of_a_reflection_is_a_rotation():
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (8, 3))
    R = kabsch(src, src * np.array([1, 1, -1]))[:3, :3]
    assert np.isclose(np.linalg.det(R), 1.0)


def test_ransac_finds_the_motion_among_70_percent_outliers():
    rng = np.random.default_rng(2)
    T = random_T(rng, 0.5)
    src = rng.uniform(-2, 2, (100, 3))
    dst = transform(T, src) + rng.normal(0, 0.003, (100, 3))
    bad = rng.permutation(100)[:70]
    dst[bad] = rng.uniform(-2, 2, (70, 3))
    r = ransac_rigid(src, dst, 0.02, np.random.default_rng(0))
    assert r is not None
    good = np.setdiff1d(np.arange(100), bad)
    assert set(np.flatnonzero(r.inliers)) >= set(good[:25])  # (nearly) all true inliers
    assert r.n_inliers <= 32  # and not the outliers
    dt, dr = rigid_error(r.T, T)
    assert dt < 0.005 and dr < 0.3
    assert r.rmse_m < 0.01


def test_ransac_on_random_matches_finds_no_support():
    rng = np.random.default_rng(3)
    r = ransac_rigid(rng.uniform(-2, 2, (60, 3)), rng.uniform(-2, 2, (60, 3)), 0.02, rng)
    assert r is None or r.n_inliers <= 5


def test_ransac_needs_three_matches():
    assert ransac_rigid(np.zeros((2, 3)), np.zeros((2, 3)), 0.02, np.random.default_rng()) is None


def box_cloud(rng, n=600):
    """Points and outward normals on three faces of a unit box corner (not degenerate)."""
    pts, nrm = [], []
    for ax in range(3):
        p = rng.uniform(0, 1, (n // 3, 3))
        p[:, ax] = 0
        nv = np.zeros((n // 3, 3))
        nv[:, ax] = 1
        pts.append(p)
        nrm.append(nv)
    return np.concatenate(pts), np.concatenate(nrm)


@pytest.mark.parametrize("with_anchors", [False, True])
def test_icp_point_to_plane_converges_from_a_nearby_start(with_anchors):
    rng = np.random.default_rng(4)
    dst, nrm = box_cloud(rng)
    T = random_T(rng, 0.0)
    T[:3, :3] = np.eye(3)
    # a small true motion; the source cloud is another sampling of the same surfaces
    ang = np.radians(4)
    T[:3, :3] = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    T[:3, 3] = [0.03, -0.02, 0.01]
    surf, _ = box_cloud(rng)
    src = transform(np.linalg.inv(T), surf)
    anchors = (src[:10], surf[:10]) if with_anchors else None
    res = icp_point_to_plane(src, dst, nrm, np.eye(4), max_dist_m=0.1, iters=40, anchors=anchors)
    dt, dr = rigid_error(res.T, T)
    assert dt < 0.003 and dr < 0.2, (dt, dr)
    assert res.fitness > 0.9 and res.rmse_m < 0.01  # corner points pair across faces
