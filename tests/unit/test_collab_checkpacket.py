"""Check features of real synthetic keyframes: overlapping pairs of two agents verify to
the ground-truth motion, pairs that share nothing and forged features do not."""

import numpy as np
import pytest

from mcnd.collab.align import rigid_error
from mcnd.collab.checkpacket import (
    CheckThresholds,
    KeyframeFeatures,
    extract_features,
    grid_cloud,
    smooth_depth_at,
    verify_pair,
)
from mcnd.data import open_sequence


@pytest.fixture(scope="module")
def seqs(tiny_scene):
    return open_sequence(tiny_scene / "agent1"), open_sequence(tiny_scene / "agent2")


def feats(seq, i):
    f = seq.frame(i)
    return extract_features(f.rgb, f.depth, seq.intrinsics), f.pose


def test_features_are_small_and_their_points_lie_on_the_depth(seqs):
    s1, _ = seqs
    f, _ = feats(s1, 10)
    assert 50 <= len(f.points) <= 200 and f.features.shape == (len(f.points), 64)
    assert f.features.dtype == np.uint8 and 100 <= len(f.cloud) <= 320
    wire = f.keypoints.size * 2 + f.points.size * 2 + f.features.size + f.cloud.size * 3
    assert wire <= 20_000  # int16 mm points, int8 normals, float16 keypoints
    np.testing.assert_allclose(np.linalg.norm(f.normals, axis=1), 1, atol=1e-5)
    assert np.all((f.normals * f.cloud).sum(1) < 0)  # normals face the camera
    # a keypoint's point projects back onto its pixel
    K = s1.intrinsics.K
    uv = f.points[:, :2] / f.points[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    np.testing.assert_allclose(uv, f.keypoints, atol=1e-3)


def test_depth_on_an_edge_is_refused():
    d = np.ones((10, 10), np.float32)
    d[:, 5:] = 2.0
    z = smooth_depth_at(d, np.array([[2.0, 4.0], [4.5, 4.0], [7.0, 4.0]]))
    assert z[0] == 1.0 and z[1] == 0.0 and z[2] == 2.0
    K = np.array([[10.0, 0, 10], [0, 10.0, 10], [0, 0, 1]])
    pts, nrm = grid_cloud(np.full((20, 20), 2.0, np.float32), K, 4)
    assert len(pts) and np.allclose(np.abs(nrm[:, 2]), 1)


def test_overlapping_keyframes_of_two_agents_register_to_the_gt_motion(seqs):
    s1, s2 = seqs
    rng = np.random.default_rng(0)
    accepted = 0
    for i, j in ((15, 0), (15, 29), (14, 0), (16, 28), (12, 4)):
        a, pa = feats(s1, i)
        b, pb = feats(s2, j)
        out = verify_pair(a, b, CheckThresholds(), rng)
        if out.accepted:
            accepted += 1
            dt, dr = rigid_error(out.T_ab, np.linalg.inv(pa) @ pb)
            assert dt <= 0.02 and dr <= 1.0, (i, j, dt, dr, out)
            assert out.inliers >= 12 and out.icp_rmse_m <= 0.015
    assert accepted >= 3


def test_keyframes_that_share_nothing_are_rejected(seqs):
    s1, s2 = seqs
    rng = np.random.default_rng(0)
    for i, j in ((2, 15), (0, 15), (29, 14), (1, 10)):
        out = verify_pair(feats(s1, i)[0], feats(s2, j)[0], CheckThresholds(), rng)
        assert not out.accepted, (i, j, out)


def test_a_forged_packet_is_rejected(seqs):
    s1, s2 = seqs
    rng = np.random.default_rng(0)
    a, _ = feats(s1, 15)
    b, _ = feats(s2, 0)
    # right descriptors, wrong points: the geometry does not hold
    forged = KeyframeFeatures(
        b.keypoints, rng.uniform(-3, 3, b.points.shape).astype(np.float32), b.features,
        rng.uniform(-3, 3, b.cloud.shape).astype(np.float32), b.normals,
    )  # fmt: skip
    assert not verify_pair(a, forged, CheckThresholds(), rng).accepted
    # a copy of my own packet claimed as the peer's: matches everything, but the clouds
    # then coincide with the identity; accepted (that is what it says), and it is the
    # identity motion, not a jump anywhere
    out = verify_pair(a, a, CheckThresholds(), rng)
    assert out.accepted and rigid_error(out.T_ab, np.eye(4))[0] < 1e-3
