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
    assert f.features.dtype == np.uint8 and 500 <= len(f.cloud) <= 1050
    wire = f.keypoints.size * 2 + f.points.size * 2 + f.features.size + f.cloud.size * 3
    assert wire <= 20_000  # int16 mm points, int8 normals, float16 keypoints
    # the own ICP target: a denser grid of the same depth, never on the wire
    tc, tn = f.icp_target()
    assert len(tc) >= 2 * len(f.cloud) and tc is f.target_cloud
    for c, n in ((f.cloud, f.normals), (tc, tn)):
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
        assert np.all((n * c).sum(1) < 0)  # normals face the camera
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


def _plane_depth(K: np.ndarray, n: np.ndarray, dist: float, hw: tuple[int, int]) -> np.ndarray:
    """Depth (H, W) of the plane n . X = -dist seen by a camera with intrinsics K."""
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]]
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    return (-dist / (ray @ n)).astype(np.float32)


def test_normals_of_a_noisy_plane_are_not_the_noise():
    """Kinect-like noise on a plane 1.5 m away at 320x240: the differences one pixel either
    side tilt the normals by tens of degrees (what made ICP slide); 5 px either side
    (extract_features' default at this width) keep them within a few degrees."""
    from mcnd.data.synth import kinect_noise

    K = np.array([[228.5, 0, 159.5], [0, 228.5, 119.5], [0, 0, 1]])
    n_true = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    z = _plane_depth(K, n_true, 1.5, (240, 320))
    _, z = kinect_noise(np.zeros((240, 320, 3), np.uint8), z, np.random.default_rng(0))
    err = {}
    for r in (1, 5):
        c, n = grid_cloud(z, K, 8, r)
        assert len(c) > 900
        err[r] = np.median(np.degrees(np.arccos(np.clip(n @ n_true, -1, 1))))
    assert err[1] > 15 and err[5] < 7, err


def test_checks_of_noisy_keyframes_are_precise_with_the_dense_target(seqs):
    """Kinect-like noise on the tiny scene's keyframes: the default features (1000 cloud
    points on the wire, the own 4000-point target, wide normals) register each pair
    within 1.5 cm and, on average, to under half the error of the former features
    (300 points, no own target, normals one pixel either side: 0.9 vs 2.5 cm)."""
    from mcnd.collab.checkpacket import from_packet, to_packet
    from mcnd.data.synth import kinect_noise

    s1, s2 = seqs

    def noisy(seq, i, **kw):
        f = seq.frame(i)
        rgb, d = kinect_noise(f.rgb, f.depth, np.random.default_rng(i + 100 * (seq is s2)))
        return extract_features(rgb, d, seq.intrinsics, **kw), f.pose

    mean = {}
    for name, kw in (("now", {}), ("before", dict(cloud_points=300, target_points=0, normal_px=1))):
        errs = []
        for i, j in ((15, 0), (15, 29), (14, 0), (16, 28), (12, 4)):
            a, pa = noisy(s1, i, **kw)
            b, pb = noisy(s2, j, **kw)
            wire = to_packet(b, request_id=0, kf_id=j, intrinsics=s2.intrinsics, pose=pb)
            out = verify_pair(a, from_packet(wire), CheckThresholds(), np.random.default_rng(0))
            dt, _ = rigid_error(out.T_ab, np.linalg.inv(pa) @ pb)
            if name == "now":
                assert out.accepted and dt < 0.015, (i, j, dt, out)
            errs.append(dt)
        mean[name] = float(np.mean(errs))
    assert mean["now"] < 0.5 * mean["before"], mean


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


@pytest.fixture(scope="module")
def weak_seqs(synth_scene):
    """Weak texture (contrast 0.3): SIFT at OpenCV's default contrast threshold finds a
    few dozen keypoints a frame. Overlap 0.5 for overlapping pairs; the same room at
    overlap 0.3 for pairs that share nothing."""
    near = synth_scene(texture=0.3, overlap=0.5, seed=2)
    apart = synth_scene(texture=0.3, overlap=0.3, seed=2)
    return [(open_sequence(d / "agent1"), open_sequence(d / "agent2")) for d in (near, apart)]


def _wire(seq, j, **kw):
    from mcnd.collab.checkpacket import from_packet, to_packet

    f = seq.frame(j)
    x = extract_features(f.rgb, f.depth, seq.intrinsics, **kw)
    return from_packet(to_packet(x, request_id=0, kf_id=j, intrinsics=seq.intrinsics, pose=f.pose))


def test_weak_texture_keyframes_register_to_the_gt_motion(weak_seqs):
    """SIFT again at a lower contrast threshold when a frame has few keypoints, and the
    weak path (5..11 RANSAC inliers, accepted on the dense ICP's overlap): the pairs
    register within 2 cm / 1 deg; the former features and thresholds accept none."""
    s1, s2 = weak_seqs[0]
    old_thr = CheckThresholds(weak_min_inliers=12)
    weak = 0
    for i, j in ((16, 8), (16, 10), (18, 8), (20, 6), (14, 0), (10, 28)):
        fa = s1.frame(i)
        T_gt = np.linalg.inv(fa.pose) @ s2.frame(j).pose
        a0 = extract_features(fa.rgb, fa.depth, s1.intrinsics, min_contrast=0.04)
        assert len(a0.points) < 60  # weak texture: few keypoints at the default threshold
        old = verify_pair(a0, _wire(s2, j, min_contrast=0.04), old_thr, np.random.default_rng(0))
        assert not old.accepted, (i, j, old)
        a = extract_features(fa.rgb, fa.depth, s1.intrinsics)
        assert len(a.points) == 150
        out = verify_pair(a, _wire(s2, j), CheckThresholds(), np.random.default_rng(0))
        dt, dr = rigid_error(out.T_ab, T_gt)
        assert out.accepted and dt <= 0.02 and dr <= 1.0, (i, j, dt, dr, out)
        weak += out.weak
    assert weak >= 2


def test_the_weak_path_needs_the_dense_overlap(weak_seqs):
    """A weak pair's sparse features (10 RANSAC inliers) with a peer cloud of which a fifth
    is the pair's own and the rest a frame elsewhere: ICP then finds 8 % of the cloud on
    the own surfaces, enough for the strong path's gate (5 %) but not the weak path's
    (30 %): rejected, and accepted without that gate."""
    s1, s2 = weak_seqs[0]
    fa = s1.frame(16)
    a = extract_features(fa.rgb, fa.depth, s1.intrinsics)
    b, far = _wire(s2, 8), _wire(s2, 28)
    out = verify_pair(a, b, CheckThresholds(), np.random.default_rng(0))
    assert out.accepted and out.weak and out.icp_fitness >= 0.3
    k = np.random.default_rng(0).permutation(len(b.cloud))[: len(b.cloud) // 5]
    mixed = KeyframeFeatures(
        b.keypoints, b.points, b.features, np.concatenate([b.cloud[k], far.cloud]),
        np.concatenate([b.normals[k], far.normals]),
    )  # fmt: skip
    out = verify_pair(a, mixed, CheckThresholds(), np.random.default_rng(0))
    assert not out.accepted and out.weak and 0.05 < out.icp_fitness < 0.3, out
    no_gate = CheckThresholds(weak_min_fitness=0.0)
    assert verify_pair(a, mixed, no_gate, np.random.default_rng(0)).accepted


def test_weak_texture_keyframes_that_share_nothing_are_rejected(weak_seqs):
    """Pairs with no GT overlap (bench.checks.gt_overlap under 1 %) that have the most
    putative matches among such pairs of the weak-texture room."""
    s1, s2 = weak_seqs[1]
    for i, j in ((28, 12), (24, 12), (24, 14), (24, 18), (28, 20), (8, 12), (26, 22)):
        fa = s1.frame(i)
        a = extract_features(fa.rgb, fa.depth, s1.intrinsics)
        out = verify_pair(a, _wire(s2, j), CheckThresholds(), np.random.default_rng(0))
        assert not out.accepted, (i, j, out)
