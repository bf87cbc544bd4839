"""Dense bundle adjustment kernels: Jacobians, Schur solve, pose recovery on rendered frames."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mcnd.geometry import se3
from mcnd.tracking import dba, native_ba
from mcnd.tracking.flow import DenseFlow

CAM = dba.Camera(250.0, 250.0, 159.5, 119.5)


def _random_problem(N=3, M=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = torch.rand(M, 2, generator=g, dtype=torch.float64) * torch.tensor([320.0, 240.0])
    rays = CAM.rays(grid)
    G = se3.exp(torch.randn(N, 6, generator=g, dtype=torch.float64) * 0.05)
    z = 0.4 + torch.rand(N, M, generator=g, dtype=torch.float64)
    ii = torch.tensor([0, 1, 1, 2, 0, 2])
    jj = torch.tensor([1, 0, 2, 1, 2, 0])
    P = dba.project(G, z, rays, CAM, ii, jj)
    target = P.uv + torch.randn(P.uv.shape, generator=g, dtype=torch.float64) * 0.5
    weight = 0.5 + torch.rand(len(ii), M, generator=g, dtype=torch.float64)
    edges = dba.Edges(ii, jj, target, weight)
    z_prior = z + 0.01 * torch.randn(z.shape, generator=g, dtype=torch.float64)
    return G, z, rays, edges, z_prior


def test_jacobians_match_finite_differences():
    G, z, rays, edges, _ = _random_problem()
    P = dba.project(G, z, rays, CAM, edges.ii, edges.jj)
    eps = 1e-6
    for k in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[k] = eps
        # perturb pose 1 (appears as i and as j in different edges)
        Gp = G.clone()
        Gp[1] = se3.exp(d) @ G[1]
        Pp = dba.project(Gp, z, rays, CAM, edges.ii, edges.jj)
        num = (Pp.uv - P.uv) / eps
        ana = torch.where((edges.ii == 1)[:, None, None], P.Ji[..., k], 0) + torch.where(
            (edges.jj == 1)[:, None, None], P.Jj[..., k], 0
        )
        assert torch.allclose(num, ana, atol=1e-3, rtol=1e-4)
    zp = z.clone()
    zp[0] += eps
    Pp = dba.project(G, zp, rays, CAM, edges.ii, edges.jj)
    num = (Pp.uv - P.uv) / eps
    ana = torch.where((edges.ii == 0)[:, None, None], P.Jz, 0)
    assert torch.allclose(num, ana, atol=1e-3, rtol=1e-4)


def test_normal_equations_equal_the_dense_jacobian_products():
    """linearise builds the pose blocks from Hjj and the edge adjoint (Ji = -Jj Ad) and the
    coupling as -Ej Ad: the same system as J^T W J over the full stacked Jacobian."""
    G, z, rays, edges, z_prior = _random_problem()
    N, M = z.shape
    valid = torch.ones_like(z, dtype=torch.bool)
    alpha = 0.05
    eq = dba.linearise(G, z, rays, CAM, edges, z_prior, valid, alpha=alpha, huber_px=1e9)
    H, b = dba.dense_normal_matrix(eq)
    P = dba.project(G, z, rays, CAM, edges.ii, edges.jj)
    n = 6 * N + N * M
    H_ref = torch.zeros(n, n, dtype=torch.float64)
    b_ref = torch.zeros(n, dtype=torch.float64)
    for e, (i, j) in enumerate(zip(edges.ii.tolist(), edges.jj.tolist(), strict=True)):
        J = torch.zeros(M, 2, n, dtype=torch.float64)
        J[:, :, 6 * i : 6 * i + 6] = P.Ji[e]
        J[:, :, 6 * j : 6 * j + 6] = P.Jj[e]
        J[torch.arange(M), :, 6 * N + i * M + torch.arange(M)] = P.Jz[e]
        w = (edges.weight[e] * P.valid[e])[:, None].expand(M, 2).reshape(-1)
        J = J.reshape(2 * M, n)
        H_ref += J.T @ (w[:, None] * J)
        b_ref += J.T @ (w * (edges.target[e] - P.uv[e]).reshape(-1))
    prior = alpha * CAM.fx**2
    idx = 6 * N + torch.arange(N * M)
    H_ref[idx, idx] += prior
    b_ref[6 * N :] += prior * (z_prior - z).reshape(-1)
    assert torch.allclose(H, H_ref, rtol=1e-10, atol=1e-6)
    assert torch.allclose(b, b_ref, rtol=1e-10, atol=1e-8)
    # the pose-only path of the photometric and depth terms: Ad in place of Ji
    g = torch.Generator().manual_seed(1)
    w = torch.rand(edges.weight.shape, generator=g, dtype=torch.float64)
    r = torch.randn(edges.weight.shape, generator=g, dtype=torch.float64)
    Ji, Jj = P.Ji[:, :, 0], P.Jj[:, :, 0]
    B1, v1 = dba.pose_normal_equations(N, edges.ii, edges.jj, Ji, Jj, w, r)
    B2, v2 = dba.pose_normal_equations(N, edges.ii, edges.jj, None, Jj, w, r, Ad=P.Ad)
    assert torch.allclose(B1, B2, rtol=1e-10, atol=1e-6)
    assert torch.allclose(v1, v2, rtol=1e-10, atol=1e-8)


def test_linearise_in_edge_chunks_equals_one_chunk():
    """The global BA linearises its edges in chunks (bounded memory): every chunk size gives
    the system of one chunk, with and without the depth block."""
    G, z, rays, edges, z_prior = _random_problem(N=4, M=10, seed=3)
    valid = z > 0.6
    for with_depth in (True, False):
        ref = dba.linearise(G, z, rays, CAM, edges, z_prior, valid, 0.05, with_depth=with_depth)
        for chunk in (1, 10, 25, 40):  # 1 and 10: an edge a chunk; 25: 2 edges; 40: 4 + 2
            eq = dba.linearise(
                G,
                z,
                rays,
                CAM,
                edges,
                z_prior,
                valid,
                0.05,
                with_depth=with_depth,
                chunk_points=chunk,
            )
            for a, b in ((eq.B, ref.B), (eq.v, ref.v), (eq.C, ref.C), (eq.w, ref.w)):
                assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)
            assert eq.Eb.shape == ref.Eb.shape
            assert torch.allclose(eq.Eb, ref.Eb, rtol=1e-12, atol=1e-12)
            assert torch.equal(eq.block_pose, ref.block_pose)
            assert torch.equal(eq.block_src, ref.block_src)
            assert eq.cost == pytest.approx(ref.cost, rel=1e-12)
    assert len(edges) == 6 and float(ref.B.abs().sum()) > 0


def test_schur_solve_equals_dense_solve():
    G, z, rays, edges, z_prior = _random_problem()
    valid = torch.ones_like(z, dtype=torch.bool)
    valid[1, :3] = False
    eq = dba.linearise(G, z, rays, CAM, edges, z_prior, valid, alpha=0.05, huber_px=1e9)
    fixed = torch.tensor([True, False, False])
    dxi, dz = dba.solve(eq, fixed, depth_damping=0.0, pose_damping=0.0)
    H, b = dba.dense_normal_matrix(eq)
    keep = torch.cat([torch.arange(6, 18), torch.arange(18, H.shape[0])])
    x = torch.linalg.solve(H[keep][:, keep], b[keep])
    assert torch.allclose(dxi[0], torch.zeros(6, dtype=torch.float64))
    assert torch.allclose(dxi[1:].reshape(-1), x[:12], rtol=1e-6, atol=1e-9)
    assert torch.allclose(dz.reshape(-1), x[12:], rtol=1e-6, atol=1e-9)


def test_motion_only_solve_equals_pose_block_solve():
    G, z, rays, edges, z_prior = _random_problem()
    eq = dba.linearise(G, z, rays, CAM, edges, z_prior, z > 0, alpha=0.0, huber_px=1e9)
    fixed = torch.tensor([True, False, True])
    dxi, dz = dba.solve(eq, fixed, fixed_depths=True, pose_damping=0.0)
    x = torch.linalg.solve(eq.B[6:12, 6:12], eq.v[6:12])
    assert torch.allclose(dxi[1], x, rtol=1e-6, atol=1e-10)
    assert bool((dz == 0).all())


@pytest.fixture(scope="module")
def rendered():
    from tests.tracking_scene import INTR, Room, orbit

    room = Room(seed=1)
    poses = orbit(240)[:3]
    return INTR, [room.render(T, INTR, i) for i, T in enumerate(poses)]


def test_dba_recovers_pose_perturbation(rendered):
    intr, frames = rendered
    s = 8
    v, u = np.meshgrid(
        np.arange(s // 2, intr.height, s), np.arange(s // 2, intr.width, s), indexing="ij"
    )
    grid = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    flow = DenseFlow(scale=0.5)
    images = [flow.prepare(f.rgb) for f in frames]
    ii, jj, tg, wt = [], [], [], []
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        fab, fba = flow.grid_flow(images[a], images[b], grid)
        for (i, j), f in (((a, b), fab), ((b, a), fba)):
            ii.append(i)
            jj.append(j)
            tg.append(f.target)
            wt.append(f.weight)
    edges = dba.Edges(
        torch.tensor(ii),
        torch.tensor(jj),
        torch.tensor(np.stack(tg), dtype=torch.float64),
        torch.tensor(np.stack(wt), dtype=torch.float64),
    )
    gi = grid.astype(int)
    d = np.stack([f.depth[gi[:, 1], gi[:, 0]] for f in frames]).astype(np.float64)
    valid = torch.tensor(d > 0)
    z0 = torch.tensor(1.0 / np.where(d > 0, d, 1.0))
    G_true = torch.tensor(np.stack([np.linalg.inv(f.pose) for f in frames]))
    G = G_true.clone()
    G[1] = (
        se3.exp(torch.tensor([0.03, -0.01, 0.02, 0.02, -0.01, 0.015], dtype=torch.float64)) @ G[1]
    )
    G[2] = se3.exp(torch.tensor([-0.02, 0.02, 0.01, -0.01, 0.02, 0.01], dtype=torch.float64)) @ G[2]
    z = (z0 * 1.05).clamp(dba.MIN_Z, dba.MAX_Z)  # depths off by 5 % too
    fixed = torch.tensor([True, False, False])
    rays = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy).rays(torch.tensor(grid))
    cam = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy)
    G, z, _ = dba.bundle_adjust(G, z, rays, cam, edges, z0, valid, fixed, alpha=0.05, iters=10)
    for k in (1, 2):
        D = (se3.inv(G[k]) @ G_true[k]).numpy()
        assert np.linalg.norm(D[:3, 3]) < 1e-3
        assert se3.rotation_angle_deg(D) < 0.05


def test_photometric_term_alone_recovers_small_perturbation(rendered):
    from mcnd.tracking.flow import photometric_image

    intr, frames = rendered
    cam = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy)
    v, u = np.meshgrid(np.arange(2, intr.height, 4), np.arange(2, intr.width, 4), indexing="ij")
    px = np.stack([u.ravel(), v.ravel()], 1)
    rays = cam.rays(torch.tensor(px, dtype=torch.float64))
    imgs = [photometric_image(f.rgb) for f in frames[:2]]
    d = np.stack([f.depth[px[:, 1], px[:, 0]] for f in frames[:2]]).astype(np.float64)
    term = dba.PhotoTerm(
        images=torch.cat([torch.tensor(im.reshape(3, -1)) for im in imgs], 1),
        height=intr.height,
        width=intr.width,
        rays=rays,
        z=torch.tensor(1.0 / np.where(d > 0, d, 1.0)),
        ref=torch.tensor(np.stack([im[0][px[:, 1], px[:, 0]] for im in imgs]), dtype=torch.float64),
        valid=torch.tensor(d > 0),
        ii=torch.tensor([0, 1]),
        jj=torch.tensor([1, 0]),
        weight=1.0,
    )
    G_true = torch.tensor(np.stack([np.linalg.inv(f.pose) for f in frames[:2]]))
    G = G_true.clone()
    G[1] = (
        se3.exp(torch.tensor([0.004, -0.003, 0.002, 0.002, -0.001, 0.002], dtype=torch.float64))
        @ G[1]
    )
    no_flow = dba.Edges(
        torch.tensor([0]),
        torch.tensor([1]),
        torch.zeros(1, len(px), 2, dtype=torch.float64),
        torch.zeros(1, len(px), dtype=torch.float64),
    )
    z = term.z
    G, _, _ = dba.bundle_adjust(
        G,
        z,
        rays,
        cam,
        no_flow,
        z,
        term.valid,
        torch.tensor([True, False]),
        0.0,
        15,
        fixed_depths=True,
        photo=term,
    )
    D = (se3.inv(G[1]) @ G_true[1]).numpy()
    assert np.linalg.norm(D[:3, 3]) < 5e-4
    assert se3.rotation_angle_deg(D) < 0.02


def _depth_term(intr, cam, depths, **kw) -> dba.GeoTerm:
    """The depth term of two frames' depth images against each other (edges 0 -> 1 and
    1 -> 0), on every 4th pixel; kw: GeoTerm's thresholds."""
    v, u = np.meshgrid(np.arange(2, intr.height, 4), np.arange(2, intr.width, 4), indexing="ij")
    px = np.stack([u.ravel(), v.ravel()], 1)
    d = np.stack([dp[px[:, 1], px[:, 0]] for dp in depths]).astype(np.float64)
    return dba.GeoTerm(
        depth=torch.cat([dba.depth_gradient_image(dp.astype(np.float32)) for dp in depths], 1),
        height=intr.height,
        width=intr.width,
        rays=cam.rays(torch.tensor(px, dtype=torch.float64)),
        z=torch.tensor(1.0 / np.where(d > 0, d, 1.0)),
        valid=torch.tensor(d > 0),
        ii=torch.tensor([0, 1]),
        jj=torch.tensor([1, 0]),
        weight=1.0,
        **kw,
    )


def test_depth_term_gradient_matches_finite_differences(rendered):
    """The geometric term (points of each frame against the other's depth): its gradient
    is the derivative of its cost, and a Gauss-Newton step lowers the cost."""
    intr, frames = rendered
    cam = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy)
    # quadratic Huber: the cost is smooth for the finite differences
    term = _depth_term(intr, cam, [f.depth for f in frames[:2]], huber_m=10.0)
    G_true = torch.tensor(np.stack([np.linalg.inv(f.pose) for f in frames[:2]]))
    G0 = G_true.clone()
    xi0 = torch.tensor([0.01, -0.008, 0.006, 0.004, -0.003, 0.004], dtype=torch.float64)
    G0[1] = se3.exp(xi0) @ G0[1]
    B, v, c0, _ = dba.geometric_normal_equations(G0, cam, term)
    eps = 1e-6
    num = []
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = eps
        cs = []
        for sgn in (1, -1):
            G = G0.clone()
            G[1] = se3.exp(sgn * e) @ G0[1]
            cs.append(dba.geometric_normal_equations(G, cam, term)[2])
        num.append((cs[0] - cs[1]) / (2 * eps))
    grad = -2 * v[6:].numpy()  # cost = sum w r^2, r = target - prediction, v = J^T W r
    np.testing.assert_allclose(grad, np.array(num), rtol=0.05, atol=1e-3 * np.abs(num).max())
    # one Gauss-Newton step on frame 1 lowers the cost
    dx = torch.linalg.solve(B[6:, 6:] + 1e-9 * torch.eye(6, dtype=torch.float64), v[6:])
    G1 = G0.clone()
    G1[1] = se3.exp(dx) @ G0[1]
    assert dba.geometric_normal_equations(G1, cam, term)[2] < 0.5 * c0


def test_huber_weights_are_quadratic_inside_linear_outside_zero_when_invalid():
    from mcnd.tracking.dba import huber_weights

    a = torch.tensor([0.5, 1.0, 4.0, 4.0])
    ok = torch.tensor([True, True, True, False])
    w = huber_weights(a, 2.0, ok, delta=1.0)
    assert torch.allclose(w, torch.tensor([2.0, 2.0, 0.5, 0.0]))
    # the IRLS weight times a^2 is Huber's loss gradient / a: w * a = weight * delta outside
    assert torch.isclose(w[2] * a[2], torch.tensor(2.0))


def test_depth_term_reports_its_residual_sigma_and_noisier_depth_weighs_less(rendered):
    """geometric_normal_equations' robust sigma follows the depth noise (at the true poses
    the residuals are the noise of two frames' depths), and noise_scale turns it into the
    weight factor (sigma_ref / sigma)^2 within [1/10, 10], 1 for a fixed weight."""
    intr, frames = rendered
    cam = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy)
    G = torch.tensor(np.stack([np.linalg.inv(f.pose) for f in frames[:2]]))
    rng = np.random.default_rng(0)
    sigmas = []
    for noise in (0.002, 0.008):
        deps = [f.depth + (f.depth > 0) * rng.normal(0, noise, f.depth.shape) for f in frames[:2]]
        # noisy depth has steep central differences everywhere: no edge test
        term = _depth_term(intr, cam, deps, max_grad=1.0)
        sigmas.append(dba.geometric_normal_equations(G, cam, term)[3])
    lo, hi = sigmas
    assert 0.5 * 0.002 < lo < 3 * 0.002 and 0.5 * 0.008 < hi < 3 * 0.008, sigmas
    assert hi > 2.5 * lo
    assert dba.noise_scale(hi, 0.0) == 1.0 and dba.noise_scale(float("nan"), 0.006) == 1.0
    assert dba.noise_scale(0.012, 0.006) == pytest.approx(0.25)
    assert dba.noise_scale(0.1, 0.006) == pytest.approx(0.1)  # clamped
    assert dba.noise_scale(0.001, 0.006) == pytest.approx(10.0)


def _rendered_terms(rendered):
    """A photometric and a depth term over the rendered frames' points every 6 px, their
    edges both ways, and the poses with frame 1 moved: (cam, photo, geo, G, points)."""
    from mcnd.tracking.flow import photometric_image

    intr, frames = rendered
    cam = dba.Camera(intr.fx, intr.fy, intr.cx, intr.cy)
    v, u = np.meshgrid(np.arange(2, intr.height, 6), np.arange(2, intr.width, 6), indexing="ij")
    px = np.stack([u.ravel(), v.ravel()], 1)
    rays = cam.rays(torch.tensor(px, dtype=torch.float64))
    imgs = [photometric_image(f.rgb) for f in frames]
    d = np.stack([f.depth[px[:, 1], px[:, 0]] for f in frames]).astype(np.float64)
    ii = torch.tensor([0, 1, 1, 2, 0, 2])
    jj = torch.tensor([1, 0, 2, 1, 2, 0])
    z = torch.tensor(1.0 / np.where(d > 0, d, 1.0))
    valid = torch.tensor(d > 0)
    photo = dba.PhotoTerm(
        torch.cat([torch.tensor(im.reshape(3, -1)) for im in imgs], 1),
        intr.height,
        intr.width,
        rays,
        z,
        torch.tensor(np.stack([im[0][px[:, 1], px[:, 0]] for im in imgs]), dtype=torch.float64),
        valid,
        ii,
        jj,
        weight=1.0,
    )
    depth = torch.cat([dba.depth_gradient_image(f.depth.astype(np.float32)) for f in frames], 1)
    geo = dba.GeoTerm(depth, intr.height, intr.width, rays, z, valid, ii, jj, weight=1.0)
    G = torch.tensor(np.stack([np.linalg.inv(f.pose) for f in frames]))
    G[1] = se3.exp(torch.tensor([0.01, -0.005, 0.004, 0.003, -0.002, 0.004]))[0].double() @ G[1]
    return cam, photo, geo, G, px


def test_pose_terms_in_edge_chunks_equal_one_chunk(rendered, monkeypatch):
    """The photometric and depth terms summed over edge chunks (the global BA's bounded
    memory) give the one-chunk pose block, gradient, cost and depth sigma, whether the two
    terms share their points (one projection a chunk) or not (torch code: the C kernels
    are compared with it in test_native_kernels_equal_the_torch_terms)."""
    monkeypatch.setattr(native_ba, "usable", lambda *t: None)
    cam, photo, geo, G, px = _rendered_terms(rendered)
    rays = photo.rays
    n = len(px)
    own_rays = replace(geo, rays=rays.clone())  # not the photometric term's points
    for g in (geo, own_rays):
        ref_p, ref_g = dba.pose_terms(G, cam, photo, g, chunk_points=1 << 40)
        for chunk in (n, 2 * n, 4 * n):  # one, two and four edges a chunk
            tp, tg = dba.pose_terms(G, cam, photo, g, chunk_points=chunk)
            for t, ref in ((tp, ref_p), (tg, ref_g)):
                assert torch.allclose(t.B, ref.B, rtol=1e-11, atol=1e-9)
                assert torch.allclose(t.v, ref.v, rtol=1e-11, atol=1e-9)
                assert t.cost == pytest.approx(ref.cost, rel=1e-11)
            assert dba.robust_sigma(tg.mags) == dba.robust_sigma(ref_g.mags)
        assert float(ref_p.B.abs().sum()) > 0 and ref_g.mags.numel() > 100
    # one chunk: the same bits as the terms' own functions
    B, v, c = dba.photometric_normal_equations(G, cam, photo)
    assert torch.equal(B, ref_p.B) and c == ref_p.cost
    B, v, c, sigma = dba.geometric_normal_equations(G, cam, geo)
    assert torch.equal(B, ref_g.B) and sigma == dba.robust_sigma(ref_g.mags)


def test_sample_bilinear_reads_each_frames_planes():
    """sample_bilinear on (C, N * H * W) planes: each edge reads its own frame jj[e], each
    channel its own plane, bilinearly (against a direct float64 evaluation), and `lowest`
    is channel 0's smallest neighbour."""
    g = torch.Generator().manual_seed(3)
    N, H, W, C = 3, 9, 11, 3
    imgs = torch.rand(N, C, H, W, generator=g)
    flat = imgs.permute(1, 0, 2, 3).reshape(C, N * H * W)
    uv = torch.stack(
        [1 + torch.rand(2, 5, generator=g) * (W - 3), 1 + torch.rand(2, 5, generator=g) * (H - 3)],
        -1,
    ).double()
    jj = torch.tensor([2, 0])
    s, inside, low = dba.sample_bilinear(flat, uv, jj, H, W)
    assert s.shape == (C, 2, 5) and bool(inside.all())
    for e in range(2):
        for p in range(5):
            x, y = float(uv[e, p, 0]), float(uv[e, p, 1])
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            ax, ay = x - x0, y - y0
            im = imgs[int(jj[e])].double()
            nb = im[:, y0 : y0 + 2, x0 : x0 + 2]
            want = (nb[:, 0, 0] * (1 - ax) + nb[:, 0, 1] * ax) * (1 - ay) + (
                nb[:, 1, 0] * (1 - ax) + nb[:, 1, 1] * ax
            ) * ay
            assert torch.allclose(s[:, e, p].double(), want, atol=1e-6)
            assert float(low[e, p]) == float(nb[0].min())


def _native_or_skip():
    if native_ba.kernels() is None:
        pytest.skip("the BA's C kernels are off (MCND_NATIVE=0) or not built (no C compiler)")


def test_native_kernels_equal_the_torch_linearisation(monkeypatch):
    """linearise by the C kernels (native_ba.c) gives the torch code's system up to float
    rounding, with and without the depth block; points behind or at the camera (invalid)
    and Huber-clipped residuals included."""
    _native_or_skip()
    G, z, rays, edges, z_prior = _random_problem(N=4, M=40, seed=5)
    z[:, :3] = 40.0  # 2.5 cm in front of its camera: Z <= 5 cm in the others, invalid
    edges.target[:, 3:6] += 5.0  # beyond the Huber threshold
    valid = z > 0.6
    for with_depth in (True, False):
        args = (G, z, rays, CAM, edges, z_prior, valid, 0.05, 1.0, with_depth)
        nat = dba.linearise(*args)
        with monkeypatch.context() as m:
            m.setattr(native_ba, "usable", lambda *t: None)
            ref = dba.linearise(*args)
        for a, b in ((nat.B, ref.B), (nat.v, ref.v), (nat.C, ref.C), (nat.w, ref.w)):
            assert torch.allclose(a, b, rtol=1e-10, atol=1e-9)
        assert nat.Eb.shape == ref.Eb.shape
        assert torch.allclose(nat.Eb, ref.Eb, rtol=1e-10, atol=1e-9)
        assert nat.cost == pytest.approx(ref.cost, rel=1e-12)
        assert not torch.equal(nat.B, torch.zeros_like(nat.B))


def test_native_kernels_equal_the_torch_terms(rendered, monkeypatch):
    """The photometric and depth terms by the C kernels give the torch code's pose block,
    gradient, cost and depth sigma up to float rounding (shared and separate points)."""
    _native_or_skip()
    cam, photo, geo, G, _ = _rendered_terms(rendered)
    own_rays = replace(geo, rays=photo.rays.clone())
    for g in (geo, own_rays):
        nat = dba.pose_terms(G, cam, photo, g)
        with monkeypatch.context() as m:
            m.setattr(native_ba, "usable", lambda *t: None)
            ref = dba.pose_terms(G, cam, photo, g)
        for t, r in zip(nat, ref, strict=True):
            assert torch.allclose(t.B, r.B, rtol=1e-10, atol=1e-6)
            assert torch.allclose(t.v, r.v, rtol=1e-10, atol=1e-6)
            assert t.cost == pytest.approx(r.cost, rel=1e-10)
            assert float(t.B.abs().sum()) > 0
        assert nat[1].mags.numel() == ref[1].mags.numel() > 100
        assert dba.robust_sigma(nat[1].mags) == pytest.approx(dba.robust_sigma(ref[1].mags))
