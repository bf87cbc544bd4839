"""The faster synth paths give the former results to the bit (former code kept here)."""

from __future__ import annotations

import numpy as np

from mcnd.data import synth as S


def _albedo_former(mats, mat_id, p, n, footprint):
    """albedo before its row blocks and in-place temporaries."""
    out = np.empty((len(p), 3), np.float32)
    fp = np.broadcast_to(np.asarray(footprint, dtype=np.float32), (len(p),))
    p32, n32 = p.astype(np.float32), n.astype(np.float32)
    order = np.argsort(mat_id, kind="stable")
    ids, starts = np.unique(mat_id[order], return_index=True)
    bounds = list(starts[1:]) + [len(order)]
    for m, a, b in zip(ids, starts, bounds, strict=True):
        idx = order[a:b]
        k = mats.k[m].astype(np.float32)
        kp = p32[idx] @ k.T
        kn = n32[idx] @ k.T
        kt2 = np.maximum((k * k).sum(1)[None, :] - kn * kn, 0.0)
        att = np.exp(-0.5 * kt2 * (0.5 * fp[idx, None]) ** 2)
        s = np.sin(kp + mats.phase[m].astype(np.float32)[None, :]) * att
        out[idx] = mats.base[m][None, :] + s @ mats.amp[m].astype(np.float32)
    return np.clip(out, 0.0, 1.0)


def test_albedo_blocks_equal_the_one_pass_albedo():
    """Materials of a built room; one material over several blocks, some in one, one
    absent; footprint per point and scalar."""
    scene = S.build_scene(S.SynthSpec(agents=1, width=32, height=24))
    mats = scene.materials
    rng = np.random.default_rng(0)
    N = 3 * S.ALBEDO_BLOCK + 17
    mat_id = np.where(rng.uniform(size=N) < 0.6, 2, rng.integers(0, len(mats.k) - 1, N))
    p = rng.uniform(-4, 4, (N, 3))
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    fp = rng.uniform(0.001, 0.05, N)
    for f in (fp, 0.03):
        got = S.albedo(mats, mat_id, p, n, f)
        assert got.dtype == np.float32 and got.shape == (N, 3)
        np.testing.assert_array_equal(got, _albedo_former(mats, mat_id, p, n, f))


def test_look_poses_equal_look_pose():
    rng = np.random.default_rng(1)
    F = 500
    pos = rng.normal(size=(F, 3))
    yaw, pitch, roll = rng.uniform(-3.2, 3.2, F), rng.uniform(-1.4, 1.4, F), rng.normal(0, 0.1, F)
    ref = np.stack([S.look_pose(pos[i], yaw[i], pitch[i], roll[i]) for i in range(F)])
    np.testing.assert_array_equal(S.look_poses(pos, yaw, pitch, roll), ref)


def test_pixel_rays_with_kept_dirs_equal_the_former_rays():
    intr = S.SynthSpec(width=40, height=30).intrinsics()
    T = S.look_pose(np.array([0.5, -1.0, 1.4]), 0.7, -0.2, 0.05)
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    dw = d[..., 0:1] * T[:3, 0] + d[..., 1:2] * T[:3, 1] + d[..., 2:3] * T[:3, 2]
    ref = np.concatenate([np.broadcast_to(T[:3, 3], dw.shape), dw], -1).astype(np.float32)
    np.testing.assert_array_equal(S.pixel_rays(intr, T), ref)
    np.testing.assert_array_equal(S.pixel_rays(intr, T, S.camera_dirs(intr)), ref)


def _render_former(scene, intr, pose):
    """render before its uint8-only output and all-hit shortcut."""
    rays, t, hit, ans = S._cast(scene, intr, pose)
    H, W = t.shape
    rgb = np.zeros((H, W, 3), np.float64)
    idx = np.flatnonzero(hit.reshape(-1))
    r = rays.reshape(-1, 6)[idx].astype(np.float64)
    z = t.reshape(-1)[idx].astype(np.float64)
    p = r[:, :3] + z[:, None] * r[:, 3:]
    n = ans["primitive_normals"].numpy().reshape(-1, 3)[idx].astype(np.float64)
    dnorm = r[:, 3:] / np.linalg.norm(r[:, 3:], axis=1, keepdims=True)
    cos = (n * dnorm).sum(1)
    n = np.where(cos[:, None] > 0, -n, n)
    tri = ans["primitive_ids"].numpy().reshape(-1)[idx].astype(np.int64)
    footprint = z / intr.fx / np.maximum(np.abs(cos), 0.25)
    col = scene.shade(p, n, S.albedo(scene.materials, scene.tri_material[tri], p, n, footprint))
    rgb.reshape(-1, 3)[idx] = col
    depth = np.where(hit, t, 0.0).astype(np.float32)
    return np.round(rgb * 255).astype(np.uint8), depth


def test_render_and_kinect_noise_equal_the_former_code():
    """A view inside the room (every ray hits) and one from 7 m outside it (part of the
    image empty); kinect_noise's in-place temporaries: the same images from the same draws."""
    spec = S.SynthSpec(agents=1, width=64, height=48)
    scene = S.build_scene(spec)
    intr = spec.intrinsics()
    lo, hi = scene.bounds()
    mid = (lo + hi) / 2
    inside = S.look_pose(mid, 0.3, -0.1)
    outside = S.look_pose(np.array([hi[0] + 7.0, mid[1], mid[2]]), np.pi, 0.0)
    for T, full in ((inside, True), (outside, False)):
        rgb, depth = S.render(scene, intr, T, S.camera_dirs(intr))
        ref_rgb, ref_depth = _render_former(scene, intr, T)
        assert (depth > 0).all() == full and (depth > 0).any()
        np.testing.assert_array_equal(rgb, ref_rgb)
        np.testing.assert_array_equal(depth, ref_depth)
    for view in (inside, outside):  # depth edges, holes and the empty part of the image
        rgb, depth = S.render(scene, intr, view)
        r1, r2 = np.random.default_rng(4), np.random.default_rng(4)
        got = S.kinect_noise(rgb, depth, r1)
        ref = _kinect_noise_former(rgb, depth, r2)
        for a, b in zip(got, ref, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        assert (got[1] == 0).any() and (got[1] > 0).any() and r1.random() == r2.random()


def _kinect_noise_former(rgb, depth, rng):
    """kinect_noise before its in-place temporaries."""
    import cv2

    z = depth.astype(np.float64)
    valid = z > 0
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    zn = z + rng.normal(size=z.shape) * sigma
    pad = np.pad(z, 1, mode="edge")
    jump = np.zeros_like(z)
    for dy, dx in ((0, 1), (1, 0), (2, 1), (1, 2)):
        jump = np.maximum(jump, np.abs(pad[dy : dy + z.shape[0], dx : dx + z.shape[1]] - z))
    edge = (jump > 0.04 + 0.03 * z) | ~valid
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    drop = (edge & (rng.uniform(size=z.shape) < 0.8)) | (rng.uniform(size=z.shape) < 0.003)
    zn = np.where(valid & ~drop & (zn > 0.3), zn, 0.0).astype(np.float32)
    noisy = np.clip(np.round(rgb.astype(np.float64) + rng.normal(0, 2.0, rgb.shape)), 0, 255)
    return noisy.astype(np.uint8), zn
