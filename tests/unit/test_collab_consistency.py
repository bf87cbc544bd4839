"""Registration refinement by the consistency loss, on a field with a known shape."""

from __future__ import annotations

import numpy as np
import torch

from mcnd.collab.align import rigid_error
from mcnd.collab.consistency import RefineParams, refine_registration
from mcnd.field.hybrid import FieldOutput
from mcnd.geometry.se3 import exp_np
from mcnd.render.rays import pixel_rays
from mcnd.render.renderer import Renderer

TRUNC = 0.1
K = np.array([[40.0, 0, 23.5], [0, 40.0, 17.5], [0, 0, 1]])
W, H = 48, 36


def scene_sdf_m(x: torch.Tensor) -> torch.Tensor:
    """A floor (z = 0) with two spheres and a box on it, metres; no symmetry left."""
    floor = x[:, 2]
    s1 = (x - torch.tensor([0.30, 0.20, 0.15])).norm(dim=-1) - 0.15
    s2 = (x - torch.tensor([-0.25, 0.35, 0.10])).norm(dim=-1) - 0.10
    q = (x - torch.tensor([-0.25, -0.25, 0.10])).abs() - torch.tensor([0.15, 0.08, 0.10])
    box = q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)
    return torch.minimum(torch.minimum(floor, s1), torch.minimum(s2, box))


def scene_rgb(x: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [
            0.5 + 0.3 * torch.sin(9 * x[:, 0]),
            0.5 + 0.3 * torch.cos(7 * x[:, 1] + 3 * x[:, 2]),
            0.5 + 0.2 * torch.sin(5 * (x[:, 0] + x[:, 1])),
        ],
        -1,
    )


def field_in(T_world_from_local: np.ndarray):
    """The scene as a field living in a frame whose points map to the scene by T."""
    T = torch.as_tensor(T_world_from_local, dtype=torch.float32)

    def q(x, with_color=True, color_mask=None):
        y = x @ T[:3, :3].T + T[:3, 3]
        sdf = torch.tanh(scene_sdf_m(y) / TRUNC)
        return FieldOutput(sdf, scene_rgb(y) if with_color else None)

    return q


def look_at(eye, target) -> np.ndarray:
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def rays_of(cams: list[np.ndarray]):
    """Every pixel of each camera (W x H at K): origins, dirs, depth by sphere tracing."""
    v, u = np.mgrid[0:H, 0:W]
    uv = torch.tensor(np.stack([u.ravel(), v.ravel()], -1), dtype=torch.float32)
    Kt = torch.tensor(K, dtype=torch.float32)
    os_, ds = zip(
        *[pixel_rays(uv, Kt, torch.tensor(c, dtype=torch.float32)) for c in cams], strict=True
    )
    o, d = torch.cat(os_), torch.cat(ds)
    t = torch.full((len(o),), 0.1)
    for _ in range(80):
        t = t + scene_sdf_m(o + t[:, None] * d) / d.norm(dim=-1)
    hit = scene_sdf_m(o + t[:, None] * d).abs() < 1e-3
    return o, d, torch.where(hit & (t < 3.0), t, torch.zeros_like(t))


def renderer() -> Renderer:
    return Renderer(12, 8, 0.05, 0.1, 3.0, TRUNC, 0.01, 0.001)


CAMS = [
    look_at([0.0, -1.0, 0.9], [0.0, 0.0, 0.1]),
    look_at([0.9, 0.2, 0.8], [0.0, 0.1, 0.1]),
    look_at([-0.6, 0.7, 0.9], [0.0, 0.0, 0.0]),
]
# the peer's frame: its points land in the own frame by T_TRUE
T_TRUE = exp_np(np.array([0.4, -0.2, 0.05, 0.0, 0.02, 0.5]))


def test_a_small_misregistration_is_refined_away():
    o, d, dep = rays_of(CAMS)
    own, peer = field_in(np.eye(4)), field_in(T_TRUE)
    start = T_TRUE @ exp_np(np.array([0.012, -0.010, 0.011, 0.008, -0.010, 0.012]))
    e0 = rigid_error(start, T_TRUE)
    assert 0.015 < e0[0] < 0.025 and 0.8 < e0[1] < 1.3  # about 2 cm, 1 degree
    res = refine_registration(own, peer, start, o, d, dep, renderer(), TRUNC)
    e1 = rigid_error(res.T_ab, T_TRUE)
    assert res.accepted, res
    assert res.loss_after < 0.2 * res.loss_before
    assert e1[0] < 0.004 and e1[1] < 0.2, (e0, e1)
    assert res.rays > 1000 and res.points > 1000
    d_m, d_deg = rigid_error(res.T_ab, start)
    assert abs(d_m - res.delta_m) < 1e-9 and abs(d_deg - res.delta_deg) < 1e-6
    doc = res.to_json()
    assert doc["refined"] is True and doc["delta_cm"] > 1.0


def test_a_bad_start_is_not_accepted_and_the_start_is_kept():
    o, d, dep = rays_of(CAMS)
    own, peer = field_in(np.eye(4)), field_in(T_TRUE)
    start = T_TRUE @ exp_np(np.array([0.10, -0.08, 0.05, 0.05, 0.08, -0.10]))
    res = refine_registration(own, peer, start, o, d, dep, renderer(), TRUNC)
    assert not res.accepted
    assert res.reason in ("correction_too_large", "no_gain")
    assert np.array_equal(res.T_ab, start)


def test_the_refinement_stays_where_it_starts_right():
    o, d, dep = rays_of(CAMS)
    own, peer = field_in(np.eye(4)), field_in(T_TRUE)
    res = refine_registration(own, peer, T_TRUE, o, d, dep, renderer(), TRUNC)
    assert not res.accepted and res.reason == "no_gain"  # nothing to gain: keep it
    assert rigid_error(res.T_solved, T_TRUE)[0] < 0.002


def test_too_few_rays_tries_nothing():
    o, d, dep = rays_of(CAMS[:1])
    own, peer = field_in(np.eye(4)), field_in(T_TRUE)
    p = RefineParams(min_rays=10**6)
    res = refine_registration(own, peer, T_TRUE, o, d, dep, renderer(), TRUNC, p)
    assert not res.accepted and res.reason == "too_few_rays" and res.iters == 0


def _fitted_chain(seed: int, T_world_from_local: np.ndarray, steps: int = 150):
    """A tiny SubmapChain fitted (by regression) to the scene seen from a local frame."""
    from mcnd.config import FieldConfig
    from mcnd.field.bounds import Box
    from mcnd.field.hybrid import SubmapChain

    torch.manual_seed(seed)
    cfg = FieldConfig(
        hash_levels=6,
        hash_log2_size=11,
        hash_color_levels=2,
        hash_color_log2_size=8,
        triplane_channels=4,
        hidden=16,
        hash_finest_m=0.05,
    )
    T = np.asarray(T_world_from_local, np.float64)
    Ti = torch.as_tensor(np.linalg.inv(T), dtype=torch.float32)
    chain = SubmapChain(cfg)
    lo, hi = np.array([-1.0, -1.0, -0.3]), np.array([1.0, 1.0, 0.6])
    corners = np.array(
        [[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])]
    )
    local = corners @ Ti[:3, :3].double().numpy().T + Ti[:3, 3].double().numpy()
    chain.add(Box(local.min(0), local.max(0)))
    opt = torch.optim.Adam(chain.parameters(), lr=0.01)
    g = torch.Generator().manual_seed(seed + 1)
    for _ in range(steps):
        y = torch.rand(2048, 3, generator=g) * torch.tensor([2.0, 2.0, 0.9]) + torch.tensor(
            lo, dtype=torch.float32
        )
        x = y @ Ti[:3, :3].T + Ti[:3, 3]  # the same world points in the local frame
        out = chain.query(x)
        loss = ((out.sdf - torch.tanh(scene_sdf_m(y) / TRUNC)) ** 2).mean()
        loss = loss + ((out.rgb - scene_rgb(y)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for p_ in chain.parameters():
        p_.requires_grad_(False)
    return lambda x, with_color=True, color_mask=None: chain.query(x, None, with_color, color_mask)


def test_two_learned_fields_refine_a_small_misregistration():
    # two fields fitted independently (own seed, own frame), as two agents' maps would be
    own, peer = _fitted_chain(0, np.eye(4)), _fitted_chain(1, T_TRUE)
    o, d, dep = (v[::4] for v in rays_of(CAMS))
    start = T_TRUE @ exp_np(np.array([0.012, -0.010, 0.011, 0.008, -0.010, 0.012]))
    e0 = rigid_error(start, T_TRUE)
    res = refine_registration(own, peer, start, o, d, dep, renderer(), TRUNC)
    e1 = rigid_error(res.T_ab, T_TRUE)
    assert res.accepted, res
    assert e1[0] < e0[0] / 3 and e1[1] < e0[1] / 2, (e0, e1)
