"""Overlap region, distillation and the blended global field, on tiny fields with known SDFs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcnd.collab.distill import FrameQuery, disagreement_cm, distill_round
from mcnd.collab.globalmap import AgentView, blended_query
from mcnd.collab.region import backproject_depths, in_frusta, overlap_region
from mcnd.config import FieldConfig
from mcnd.field.bounds import Box
from mcnd.field.hybrid import SubmapChain

TRUNC = 0.1
K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])


def _look_down(x: float, y: float, h: float) -> np.ndarray:
    """camera-to-world at (x, y, h) looking along -z (at the floor z = 0)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, h]
    return T


def _two_keyframe_store():
    """An 80 x 60 camera and a store of two keyframes looking down from 1 m at x 0 and 0.2."""
    from mcnd.mapping.keyframes import KeyframeStore
    from mcnd.types import Frame, Intrinsics

    intr = Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5)
    store = KeyframeStore(intr, 4, 100)
    for k, x in enumerate((0.0, 0.2)):
        f = Frame(k, k / 30, np.zeros((60, 80, 3), np.uint8), np.ones((60, 80), np.float32))
        store.add(k, f, _look_down(x, 0, 1.0))
    return intr, store


def _tiny_chain(seed: int, log2_size: int = 10, color_log2_size: int = 8) -> SubmapChain:
    torch.manual_seed(seed)
    cfg = FieldConfig(
        hash_levels=4,
        hash_log2_size=log2_size,
        hash_color_levels=2,
        hash_color_log2_size=color_log2_size,
        triplane_channels=4,
        hidden=16,
        hash_finest_m=0.1,
    )
    chain = SubmapChain(cfg)
    chain.add(Box(np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.0])))
    return chain


def _fit_plane(chain: SubmapChain, z0: float, colour: float, steps: int = 150) -> None:
    """Fit sdf = tanh((z - z0) / TRUNC) and a uniform grey, by direct regression."""
    opt = torch.optim.Adam(chain.parameters(), lr=0.02)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        x = torch.rand(2048, 3, generator=g) * torch.tensor([3.0, 3.0, 0.6]) - torch.tensor(
            [1.5, 1.5, 0.3]
        )
        out = chain.query(x)
        loss = ((out.sdf - torch.clamp((x[:, 2] - z0) / TRUNC, -1, 1)) ** 2).mean()
        loss = loss + ((out.rgb - colour) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_in_frusta_counts_cameras_and_depth_range():
    cams = np.stack([_look_down(0, 0, 1.0), _look_down(0.5, 0, 1.0)])
    pts = np.array([[0.0, 0, 0], [0.5, 0, 0], [5.0, 0, 0], [0.0, 0, 1.5]])
    n = in_frusta(pts, cams, K, 80, 60, 0.1, 3.0)
    assert n.tolist() == [2, 2, 0, 0]
    assert in_frusta(pts, cams, K, 80, 60, 0.1, 0.5).tolist() == [0, 0, 0, 0]


def test_overlap_region_is_what_both_saw():
    # own keyframes see the floor around x = 0; the peer's cameras sit over x = +0.6
    own = np.stack([_look_down(0.0, 0, 1.0), _look_down(0.2, 0, 1.0)])
    depth = np.ones((2, 60, 80), np.float32)
    pts, which = backproject_depths(depth, own, K, stride=2)
    assert np.allclose(pts[:, 2], 0.0, atol=1e-9)
    peer = np.stack([_look_down(0.6, 0, 1.0)])
    reg = overlap_region(pts, which, [10, 11], peer, [7], K, 80, 60, 0.1, 3.0, voxel_m=0.05)
    assert len(reg) > 0 and reg.own_kfs == [10, 11] and reg.peer_kfs == [7]
    # every region voxel is inside the peer's view: x from 0.6 - 0.66 to 0.6 + 0.66
    assert reg.centres[:, 0].min() > 0.6 - 0.7 and reg.centres[:, 0].max() < 0.6 + 0.7
    far = overlap_region(
        pts, which, [10, 11], np.stack([_look_down(5, 0, 1.0)]), [7], K, 80, 60, 0.1, 3.0
    )
    assert len(far) == 0 and far.own_kfs == [] and far.peer_kfs == []
    s = reg.sample(100, np.random.default_rng(0))
    assert reg.contains(s).all()


def test_distillation_pulls_the_own_field_to_the_peer():
    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(own, 0.04, 0.3)
    _fit_plane(peer, 0.0, 0.6)
    # the peer lives in a frame shifted by 0.5 m in x: T_local_from_global moves points there
    T_peer_from_global = np.eye(4)
    T_peer_from_global[0, 3] = -0.5
    peer_g = FrameQuery(
        lambda x, with_color=True, color_mask=None: peer.query(x, None, with_color),
        T_peer_from_global,
    )
    own_q = lambda x, with_color=True, color_mask=None: own.query(x, None, with_color)
    depth = np.ones((1, 60, 80), np.float32)
    pts, which = backproject_depths(depth, _look_down(0.0, 0, 1.0)[None], K, 2)
    reg = overlap_region(
        pts, which, [0], _look_down(0.0, 0, 1.0)[None], [0], K, 80, 60, 0.1, 3.0, voxel_m=0.1
    )
    probe = torch.as_tensor(reg.sample(2000, np.random.default_rng(5)), dtype=torch.float32)
    before = disagreement_cm(own_q, peer_g, probe, TRUNC)
    assert before > 2.0  # 4 cm apart
    opt = torch.optim.Adam(own.parameters(), lr=0.01)
    res = distill_round(
        own_q, peer_g, opt, reg, None, TRUNC, iters=60, n_points=2048, rng=np.random.default_rng(0)
    )
    assert res.disagreement_before_cm == pytest.approx(before, rel=0.3)
    assert res.disagreement_after_cm < before / 3
    assert res.last.total < res.first.total
    # colour moved towards the peer's too
    with torch.no_grad():
        assert abs(float(own.query(probe).rgb.mean()) - 0.6) < 0.1
    # the peer was only read
    with torch.no_grad():
        assert float(
            peer.query(probe[:10] + torch.tensor([-0.5, 0, 0])).rgb.mean()
        ) == pytest.approx(0.6, abs=0.05)


def test_distill_loss_renders_both_fields_and_trains_only_the_own():
    from mcnd.collab.distill import distill_loss
    from mcnd.config import RenderConfig
    from mcnd.render.rays import pixel_rays
    from mcnd.render.renderer import make_renderer

    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(own, 0.05, 0.3, steps=60)
    _fit_plane(peer, 0.0, 0.6, steps=60)
    qo = lambda x, with_color=True, color_mask=None: own.query(x, None, with_color, color_mask)
    qp = lambda x, with_color=True, color_mask=None: peer.query(x, None, with_color, color_mask)
    ren = make_renderer(RenderConfig(n_stratified=8, n_surface=6), TRUNC)
    uv = torch.rand(64, 2) * torch.tensor([79.0, 59.0])
    o, d = pixel_rays(
        uv,
        torch.tensor(K, dtype=torch.float32),
        torch.tensor(_look_down(0, 0, 1.0), dtype=torch.float32),
    )
    pts = torch.rand(256, 3) * 0.4 - 0.2
    for p in [*own.parameters(), *peer.parameters()]:
        p.grad = None  # left over from the fits
    loss, terms = distill_loss(qo, qp, pts, (o, d, torch.ones(64)), ren)
    assert terms.depth > 1e-4 and terms.sdf > 0 and terms.rgb > 0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in own.parameters())
    assert all(p.grad is None for p in peer.parameters())


def test_blended_query_answers_where_each_agent_saw():
    a, b = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(a, 0.0, 0.2)
    _fit_plane(b, 0.1, 0.8)  # a different answer, so the blend is visible
    qa = lambda x, with_color=True, color_mask=None: a.query(x, None, with_color)
    qb = lambda x, with_color=True, color_mask=None: b.query(x, None, with_color)
    va = AgentView(1, qa, _look_down(-0.6, 0, 1.0)[None], K, 80, 60, 0.1, 3.0)
    vb = AgentView(2, qb, _look_down(0.6, 0, 1.0)[None], K, 80, 60, 0.1, 3.0)
    q = blended_query([va, vb])
    x = torch.tensor([[-1.1, 0, 0.0], [1.1, 0, 0.0], [0.0, 0, 0.0], [5.0, 5.0, 0.0]])
    out = q(x)
    ra, rb = qa(x).rgb.detach(), qb(x).rgb.detach()
    assert torch.allclose(out.rgb[0], ra[0], atol=1e-5)  # only agent 1 saw x = -1.1
    assert torch.allclose(out.rgb[1], rb[1], atol=1e-5)  # only agent 2 saw x = +1.1
    mid = float(out.rgb[2].mean())
    assert 0.3 < mid < 0.7  # both saw x = 0: a blend
    assert float(out.sdf[3]) == 1.0  # nobody saw it: free space


def test_fusion_round_between_registered_agents():
    from mcnd.collab.fusion import Fusion

    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(own, 0.04, 0.3)
    # the peer's frame is the global frame moved by +0.5 m in x: its field (the floor at
    # z = 0) is the same in its own coordinates
    _fit_plane(peer, 0.0, 0.6)
    T_own, T_peer = np.eye(4), np.eye(4)
    T_peer[0, 3] = 0.5  # peer frame -> global
    intr, store = _two_keyframe_store()
    fusion = Fusion(
        lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0, voxel_m=0.1, iters=60, lr=0.01
    )
    assert not fusion.due(2)
    fusion.set_peer_weights(2, peer.state(), version=3)
    assert not fusion.due(2)  # no keyframe poses of the peer yet
    fusion.set_peer_keyframes(2, {5: _look_down(-0.5, 0, 1.0)})  # over global x = 0
    assert fusion.due(2)
    rnd = fusion.run_round(2, own, None, store, T_own, T_peer)
    assert rnd.region_voxels > 0 and rnd.own_kfs == 2 and rnd.peer_kfs == 1
    r = rnd.result
    assert r.disagreement_before_cm > 2.0 and r.disagreement_after_cm < r.disagreement_before_cm / 3
    assert not fusion.due(2)  # nothing new from the peer
    fusion.set_peer_weights(2, peer.state(), version=4)
    assert not fusion.due(2)  # same weights: no change worth a round
    _fit_plane(peer, 0.02, 0.6, steps=20)
    fusion.set_peer_weights(2, peer.state(), version=5)
    assert fusion.due(2)
    rep = fusion.report()
    assert rep["rounds"][0]["peer_version"] == 3 and rep["peers"]["2"]["version"] == 5


def test_rendered_views_find_the_peers_surface():
    from mcnd.collab.fusion import Fusion
    from mcnd.mapping.keyframes import KeyframeStore
    from mcnd.types import Intrinsics

    peer = _tiny_chain(1)
    _fit_plane(peer, 0.0, 0.6)
    intr = Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5)
    fusion = Fusion(lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0)
    fusion.set_peer_weights(2, peer.state(), version=1)
    fusion.set_peer_keyframes(2, {0: _look_down(0.0, 0, 1.0), 1: _look_down(0.3, 0, 0.8)})
    store = KeyframeStore(intr, 4, 10)
    c2w, depth = fusion.rendered_views(2, store.uv, store.grid_hw, far_m=2.0)
    assert c2w.shape == (2, 4, 4) and depth.shape == (2, *store.grid_hw)
    # the floor z = 0 seen from 1.0 m and 0.8 m straight down
    assert abs(float(np.median(depth[0])) - 1.0) < 0.03
    assert abs(float(np.median(depth[1])) - 0.8) < 0.03


def test_spaced_views_keep_one_view_a_step_of_the_path():
    from mcnd.collab.fusion import spaced_views

    slide = np.stack([_look_down(0.01 * i, 0, 1.0) for i in range(21)])  # 1 cm a keyframe
    assert spaced_views(slide, 0.045, 3.0, 80) == [0, 5, 10, 15, 20]
    assert spaced_views(slide, 0.045, 3.0, 3) == [0, 10, 20]  # then at most max_views, evenly
    turn = []
    for i in range(10):  # standing still, turning 1 degree a keyframe
        T = _look_down(0, 0, 1.0)
        a = np.radians(i)
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        T[:3, :3] = Rz @ T[:3, :3]
        turn.append(T)
    assert spaced_views(np.stack(turn), 0.05, 2.9, 80) == [0, 3, 6, 9]
    assert spaced_views(np.stack(turn[:1] * 5), 0.05, 3.0, 80) == [0]  # a camera at rest
    assert spaced_views(np.zeros((0, 4, 4)), 0.05, 3.0, 80) == []


def _floor_error_cm(chain, x_lo: float, x_hi: float) -> float:
    """Mean |sdf| (cm) of a field on the floor z = 0 over x in [x_lo, x_hi], |y| < 0.5."""
    g = np.random.default_rng(9)
    p = np.c_[g.uniform(x_lo, x_hi, 4000), g.uniform(-0.5, 0.5, 4000), np.zeros(4000)]
    with torch.no_grad():
        out = chain.query(torch.as_tensor(p, dtype=torch.float32), with_color=False)
    return float(out.sdf.abs().mean()) * TRUNC * 100


def test_own_data_term_keeps_what_only_the_own_keyframes_saw():
    """The own keyframes see the floor over x in [-0.66, 1.26], the peer's camera over
    [-0.66, 0.06], where the peer's floor is 4 cm off. Distillation alone moves the own
    floor OUTSIDE the overlap too (a tri-plane row is shared along an axis): no
    forgetting is the own data loss on the own keyframes (fusion.own_rays,
    fusion.own_weight) riding along: there the own floor stays where it was, in the
    overlap it goes part of the way, and the disagreement still falls."""
    from mcnd.collab.fusion import Fusion
    from mcnd.config import FusionConfig, MappingConfig, RenderConfig
    from mcnd.mapping.keyframes import KeyframeStore
    from mcnd.mapping.losses import LossWeights
    from mcnd.render.renderer import make_renderer
    from mcnd.types import Frame, Intrinsics

    fc = FusionConfig.for_preset("cpu")
    peer = _tiny_chain(1)
    _fit_plane(peer, 0.04, 0.3)
    T_own, T_peer = np.eye(4), np.eye(4)
    T_peer[0, 3] = 0.5
    intr = Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5)
    store = KeyframeStore(intr, 4, 100)
    for k, x in enumerate((0.0, 0.6)):
        rgb = np.full((60, 80, 3), 77, np.uint8)  # grey 0.3
        store.add(k, Frame(k, k / 30, rgb, np.ones((60, 80), np.float32)), _look_down(x, 0, 1.0))
    weights = LossWeights.from_config(MappingConfig(truncation_m=TRUNC))
    out, dis = {}, {}
    for own_rays in (0, fc.own_rays):
        own = _tiny_chain(0)
        _fit_plane(own, 0.0, 0.3)
        torch.manual_seed(0)
        ren = make_renderer(RenderConfig(n_stratified=8, n_surface=6), TRUNC)
        fusion = Fusion(
            lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0, voxel_m=0.1, iters=20, lr=0.01,
            n_own_rays=own_rays, loss_weights=weights, own_weight=fc.own_weight,
        )  # fmt: skip
        fusion.set_peer_weights(2, peer.state(), version=1)
        fusion.set_peer_keyframes(2, {5: _look_down(-1.1, 0, 1.0)})  # global x = -0.6
        assert _floor_error_cm(own, 0.4, 1.2) < 0.4
        rs = []
        for _ in range(3):
            fusion.peers[2].changed = 1.0  # the peer moved: a new round
            rs.append(fusion.run_round(2, own, ren, store, T_own, T_peer).result)
            assert (rs[-1].last.own > 0) == (own_rays > 0)
        out[own_rays] = _floor_error_cm(own, 0.4, 1.2)
        dis[own_rays] = (rs[0].disagreement_before_cm, rs[-1].disagreement_after_cm)
    assert out[0] > 1.0  # measured 1.9 cm: forgotten where only the own keyframes saw
    assert out[fc.own_rays] < 0.4 and out[fc.own_rays] < 0.3 * out[0]  # measured 0.14
    assert dis[fc.own_rays][1] < 0.5 * dis[fc.own_rays][0]  # measured 3.98 -> 1.39 cm


def test_global_mesh_drops_sheets_off_every_observed_surface():
    """Two agents saw a floor; agent 2's field also holds balls in the free space above it
    (what a field can leave where its agent saw no surface): the blend meshes the near
    one unless vertices off every observed surface go (fusion.global_mesh_keep_m); the
    far one (beyond the blend weights' reach of any observed point) reads free space."""
    from mcnd.collab.globalmap import blended_mesh
    from mcnd.mesh.extract import ViewSet

    def plane(x, with_color=True, color_mask=None, ball=False):
        s = x[:, 2]
        if ball:
            s = torch.minimum(s, (x - torch.tensor([0.55, 0.0, 0.2])).norm(dim=1) - 0.08)
            s = torch.minimum(s, (x - torch.tensor([0.35, 0.0, 0.6])).norm(dim=1) - 0.07)
        sdf = torch.clamp(s / TRUNC, -1, 1)
        from mcnd.field.hybrid import FieldOutput

        return FieldOutput(sdf, torch.full((len(x), 3), 0.5) if with_color else None)

    c2w = [_look_down(-0.2, 0, 1.0), _look_down(0.2, 0, 1.0)]
    parts = [
        AgentView(1, plane, c2w[0][None], K, 80, 60, 0.1, 3.0),
        AgentView(2, lambda x, with_color=True, color_mask=None: plane(x, with_color, ball=True),
                  c2w[1][None], K, 80, 60, 0.1, 3.0),
    ]  # fmt: skip
    depth = np.ones((2, 60, 80), np.float32)  # both looked at the floor 1 m below
    pts = np.concatenate([backproject_depths(depth[i : i + 1], c2w[i][None], K)[0] for i in (0, 1)])
    pts = np.r_[pts, [[-0.5, 0.0, 0.6]]]  # one observed point up there: the box reaches it
    views = ViewSet(
        torch.tensor(K, dtype=torch.float32),
        torch.tensor(np.linalg.inv(np.stack(c2w)), dtype=torch.float32),
        torch.from_numpy(depth),
        1,
        0,
    )
    kept = blended_mesh(parts, pts, views, 0.04, TRUNC, keep_near_m=0.05)
    every = blended_mesh(parts, pts, views, 0.04, TRUNC, keep_near_m=0.0)
    assert (every.vertices[:, 2] > 0.1).sum() > 20  # the near ball is meshed without the rule
    assert (every.vertices[:, 2] > 0.4).sum() == 0  # the far one never
    assert len(kept.vertices) and (kept.vertices[:, 2] > 0.1).sum() == 0
    floor = np.abs(every.vertices[:, 2]) <= 0.05
    assert np.abs(kept.vertices[:, 2]).max() <= 0.05
    assert len(kept.vertices) >= 0.95 * floor.sum()  # the floor stays, whole


def test_blend_weight_counts_only_cameras_that_saw_the_point():
    """A camera that looked at a point through a wall (its depth ends 0.5 m before the
    point) did not see it: with the depth its keyframes observed, it adds no weight."""
    from mcnd.collab.region import DepthViews

    cam = _look_down(0.0, 0.0, 2.0)[None]
    x = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.2]])  # on the floor; above the wall
    wall = np.full((1, 60, 80), 1.5, np.float32)  # the camera saw a surface 1.5 m away
    frusta = AgentView(1, None, cam, K, 80, 60, 0.1, 3.0)
    seen = AgentView(1, None, cam, K, 80, 60, 0.1, 3.0, DepthViews(wall, 1, 0, TRUNC))
    assert (frusta.weight(x) > 0.3).all()  # both in the frustum
    w = seen.weight(x)
    assert w[0] == 0.0 and w[1] > 0.3  # the floor is behind the wall: not seen


def test_weight_lattice_reads_back_trilinearly_and_only_near_observed_points():
    from mcnd.collab.globalmap import WeightLattice
    from mcnd.field.bounds import Box

    class Linear:  # an agent whose weight is linear in x: trilinear reads it exactly
        def weight(self, g, sigma_m):
            return 0.1 + 0.2 * g[:, 0] + 0.05 * g[:, 2]

    box = Box(np.zeros(3), np.array([1.0, 1.0, 1.0]))
    lat = WeightLattice.build([Linear()], box, 0.25, 3.0)
    x = np.random.default_rng(0).uniform(0, 1, (50, 3))
    assert np.allclose(lat.at(x)[:, 0], 0.1 + 0.2 * x[:, 0] + 0.05 * x[:, 2], atol=1e-6)
    near = WeightLattice.build([Linear()], box, 0.25, 3.0, np.array([[0.0, 0.0, 0.0]]), 0.0)
    assert near.at(np.array([[0.1, 0.1, 0.1]]))[0, 0] > 0  # within a cell of the point
    assert near.at(np.array([[1.0, 1.0, 1.0]]))[0, 0] == 0  # far: free space


def test_distilled_colour_counts_only_points_near_the_peers_surface():
    """Colour off surfaces is never observed: two fields that differ in colour only far
    from the floor give no colour loss; a difference on the floor does."""
    from mcnd.collab.distill import distill_loss
    from mcnd.field.hybrid import FieldOutput

    def field(off_surface_rgb: float, on_surface_rgb: float):
        def q(x, with_color=True, color_mask=None):
            sdf = torch.clamp(x[:, 2] / TRUNC, -1, 1)
            near = (sdf.abs() < 0.3)[:, None]
            rgb = torch.where(near, on_surface_rgb, off_surface_rgb).expand(len(x), 3)
            return FieldOutput(sdf, rgb.clone())

        return q

    pts = torch.stack([torch.zeros(64), torch.zeros(64), torch.linspace(-0.1, 0.1, 64)], 1)
    _, off = distill_loss(field(0.9, 0.5), field(0.1, 0.5), pts, None, None)
    _, on = distill_loss(field(0.9, 0.5), field(0.9, 0.2), pts, None, None)
    assert off.rgb == 0.0 and off.sdf == 0.0
    assert on.rgb == pytest.approx(0.09, rel=1e-5)  # (0.5 - 0.2)^2 over the near points


def test_a_new_distillation_optimiser_warms_up():
    from mcnd.collab.fusion import Fusion

    chain = _tiny_chain(0)
    fu = Fusion(lambda: _tiny_chain(1), K, 80, 60, TRUNC, 3.0, lr=0.01, warmup_steps=4)
    opt = fu._optimizer(chain)
    lrs = []
    for _ in range(6):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
    assert lrs == pytest.approx([0.0025, 0.005, 0.0075, 0.01, 0.01, 0.01])
    assert fu._optimizer(chain) is opt  # kept from round to round: no second warm-up


def test_a_peers_field_is_held_once_by_the_record_the_chain_and_the_round_reference():
    """#11: after the linger each peer's field was held three times on the receiving side:
    the received weights (the base of the next delta), the chain rebuilt from them for
    distillation, and a flat copy at the last round (only to measure `changed`). The chain
    is built on the received arrays and the reference is its tensors: one copy, and the
    change test gives the same number as against a copy."""
    from mcnd.agent.memprobe import held_bytes
    from mcnd.collab.fusion import Fusion
    from protocol.deltas import DeltaEncoder, apply

    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(peer, 0.0, 0.6, steps=20)
    intr, store = _two_keyframe_store()
    fusion = Fusion(lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0, voxel_m=0.1, iters=2)
    enc = DeltaEncoder()  # exact float32 snapshots and int8 deltas, as a peer sends
    held = apply(None, enc.encode(peer.state(), 1, since=0))  # the daemon's record
    fusion.set_peer_weights(2, held.tensors, 1)
    fusion.set_peer_keyframes(2, {5: _look_down(0.0, 0, 1.0)})
    fusion.run_round(2, own, None, store, np.eye(4), np.eye(4))
    pf = fusion.peers[2]
    params = [k for k in held.tensors if not k.endswith(".box")]
    field_bytes = sum(held.tensors[k].nbytes for k in params)
    ptrs = {held.tensors[k].__array_interface__["data"][0] for k in params}
    assert {p.data_ptr() for p in pf.chain.parameters()} == ptrs  # the chain: the record's
    assert {t.data_ptr() for t in pf._ref} == ptrs  # the reference: the chain's tensors
    assert held_bytes((held, pf)) < 1.1 * field_bytes  # was 3x (+ buffers and poses)
    before = {k: held.tensors[k].copy() for k in params}
    vec1 = np.concatenate([held.tensors[k].ravel() for k in params])  # the old _ref
    # the peer maps on: a delta; the record moves to the new version, the old one intact
    _fit_plane(peer, 0.02, 0.6, steps=10)
    held2 = apply(held, enc.encode(peer.state(), 2, since=1))
    fusion.set_peer_weights(2, held2.tensors, 2)
    for k in params:  # the round and the new load wrote nothing into the received arrays
        np.testing.assert_array_equal(held.tensors[k], before[k])
    vec2 = np.concatenate([held2.tensors[k].ravel() for k in params])
    want = float(np.linalg.norm(vec2 - vec1) / (np.linalg.norm(vec1) + 1e-12))
    assert pf.changed == want and pf.changed > 0
    with torch.no_grad():  # the chain answers with the new weights
        x = torch.rand(64, 3)
        ref = _tiny_chain(3)
        ref.load_state(held2.tensors)
        assert torch.equal(pf.chain.query(x).sdf, ref.query(x).sdf)


def test_dropping_the_distillation_optimiser_frees_its_moments():
    """#11 soak: the distillation's Adam (two float32 copies of the own encodings) was
    held to the process's end after the final round; drop_optimizer lets it go, and a
    later round starts a fresh one (warm-up again) and still distils."""
    from mcnd.agent.memprobe import held_bytes
    from mcnd.collab.fusion import Fusion

    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(peer, 0.0, 0.6, steps=20)
    intr, store = _two_keyframe_store()
    fusion = Fusion(
        lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0, voxel_m=0.1, iters=3, warmup_steps=2
    )
    fusion.set_peer_weights(2, peer.state(), 1)
    fusion.set_peer_keyframes(2, {5: _look_down(0.0, 0, 1.0)})
    assert fusion.run_round(2, own, None, store, np.eye(4), np.eye(4)).result is not None
    enc = sum(p.numel() * p.element_size() for f in own.fields for p in f.encoding_parameters())
    seen = {("buf", p.untyped_storage().data_ptr()) for p in own.parameters()}
    held = held_bytes(fusion, seen=set(seen))
    assert fusion._opt is not None and fusion._opt[1].state
    fusion.drop_optimizer()
    assert fusion._opt is None
    assert held - held_bytes(fusion, seen=set(seen)) >= 1.5 * enc  # the moments went
    _fit_plane(peer, 0.02, 0.6, steps=10)
    fusion.set_peer_weights(2, peer.state(), 2)
    assert fusion.run_round(2, own, None, store, np.eye(4), np.eye(4)).result is not None
    assert fusion._opt[1].calls == 3  # a fresh Adam: this round's steps only


def test_free_space_votes_count_views_that_saw_past_a_point():
    """A view saw through a point when its depth at the point's pixel ends beyond it by more
    than the margin; a point on or behind the observed surface, outside the image, or at a
    pixel without depth gets no vote from it."""
    from mcnd.collab.globalmap import free_space_votes

    cams = np.stack([_look_down(0, 0, 1.0), _look_down(0.1, 0, 1.0)])
    depth = np.ones((2, 60, 80), np.float32)  # both saw the floor 1 m below
    depth[1, :, :40] = 0.0  # the second has no depth on its left half (x < 0.1)
    pts = np.array(
        [
            [0.15, 0.0, 0.5],  # free space, seen past by both
            [0.0, 0.0, 0.5],  # free space; the second has no depth there
            [0.15, 0.0, 0.0],  # on the floor
            [0.15, 0.0, 0.03],  # 3 cm in front of the floor: within a 5 cm margin
            [0.15, 0.0, -0.3],  # behind the floor
            [5.0, 0.0, 0.5],  # outside both images
        ]
    )
    votes = free_space_votes(pts, cams, depth, K, 0.05)
    assert votes.tolist() == [2, 1, 0, 0, 0, 0]
    assert free_space_votes(pts, cams, depth, K, 0.02).tolist() == [2, 1, 0, 2, 0, 0]
    assert free_space_votes(pts, cams, depth, K, 0.6).tolist() == [0] * 6


def test_carving_drops_a_peers_floater_that_own_depth_saw_through():
    """Agent 2's field holds a ball above the floor, and its rendered depth stops on it, so
    the ball is 'observed' surface for the keep rule; agent 1's sensor saw the floor
    through that space (its field, barely trained up there, does not cancel the ball in
    the blend). Support points its depth saw past (free_space_votes) go, and with
    them the ball; the floor stays."""
    from mcnd.collab.globalmap import blended_mesh, free_space_votes
    from mcnd.collab.region import DepthViews
    from mcnd.field.hybrid import FieldOutput
    from mcnd.mesh.extract import ViewSet

    def field(x, with_color=True, color_mask=None, ball=False):
        s = torch.clamp(x[:, 2] / TRUNC, -1, 1)
        if ball:
            s = torch.minimum(s, ((x - torch.tensor([0.1, 0.0, 0.4])).norm(dim=1) - 0.1) / TRUNC)
        else:  # far above its floor agent 1's field is barely trained: small, positive
            s = torch.where(x[:, 2] > 0.15, torch.full_like(s, 0.1), s)
        return FieldOutput(s.clamp(-1, 1), torch.full((len(x), 3), 0.5) if with_color else None)

    c2w = np.stack([_look_down(0.0, 0, 1.0), _look_down(0.2, 0, 1.0)])
    floor = np.ones((60, 80), np.float32)
    # agent 2's first surface along its rays: the ball's top where it is in the way
    o = c2w[1, :3, 3]
    v, u = np.mgrid[0:60, 0:80]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    dirs = rays @ c2w[1, :3, :3].T
    c, r = np.array([0.1, 0.0, 0.4]), 0.1
    oc = o - c
    b = (dirs * oc).sum(-1)
    a = (dirs * dirs).sum(-1)
    disc = b * b - a * ((oc * oc).sum() - r * r)
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    rendered = np.minimum(floor, t).astype(np.float32)  # z-depth (camera z = 1 rays)
    assert (rendered < 0.9).sum() > 50  # the ball is in agent 2's view
    # agent 2 looked from there 4 times: its blend weight there outweighs agent 1's
    c2w = np.concatenate([c2w[:1], np.repeat(c2w[1:], 4, 0)])
    depth = np.stack([floor] + [rendered] * 4)
    parts = [
        AgentView(1, field, c2w[:1], K, 80, 60, 0.1, 3.0, DepthViews(depth[:1], 1, 0, TRUNC)),
        AgentView(2, lambda x, with_color=True, color_mask=None: field(x, with_color, ball=True),
                  c2w[1:], K, 80, 60, 0.1, 3.0, DepthViews(depth[1:], 1, 0, TRUNC)),
    ]  # fmt: skip
    own = backproject_depths(depth[:1], c2w[:1], K)[0]
    peer = backproject_depths(depth[1:], c2w[1:], K)[0]
    views = ViewSet(
        torch.tensor(K, dtype=torch.float32),
        torch.tensor(np.linalg.inv(c2w), dtype=torch.float32),
        torch.from_numpy(depth),
        1,
        0,
    )
    free = free_space_votes(peer, c2w[:1], depth[:1], K, 0.05)
    assert (free > 0).sum() > 50
    kept = np.concatenate([own, peer[free == 0]])
    every = blended_mesh(parts, np.concatenate([own, peer]), views, 0.04, TRUNC, keep_near_m=0.05)
    carved = blended_mesh(parts, kept, views, 0.04, TRUNC, keep_near_m=0.05)
    assert (every.vertices[:, 2] > 0.2).sum() > 20  # uncarved: the ball is meshed
    assert (carved.vertices[:, 2] > 0.2).sum() == 0  # carved: gone
    n_floor = lambda m: (np.abs(m.vertices[:, 2]) <= 0.05).sum()  # noqa: E731
    assert n_floor(carved) >= 0.95 * n_floor(every)
