"""Renderer: weights sum to at most 1; a fronto-parallel plane renders at its depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcnd.field.hybrid import FieldOutput
from mcnd.mapping.losses import LossWeights, mapping_loss, sdf_losses
from mcnd.render.rays import pixel_rays, sample_depths
from mcnd.render.renderer import Renderer
from mcnd.render.volume import sdf_to_weights

TR = 0.1


def plane_query(z0: float, color=(0.2, 0.5, 0.8)):
    """Analytic field of the plane z = z0 seen from the origin (SDF in truncation units)."""

    def query(x, with_color=True, color_mask=None):
        sdf = ((z0 - x[:, 2]) / TR).clamp(-1, 1)
        rgb = torch.tensor(color, dtype=x.dtype).expand(x.shape[0], 3) if with_color else None
        return FieldOutput(sdf, rgb)

    return query


def test_weights_nonnegative_and_sum_at_most_one():
    torch.manual_seed(0)
    t = torch.sort(torch.rand(64, 40) * 5, -1).values
    sdf = torch.randn(64, 40) * 0.3
    for beta in (0.001, 0.01, 0.5):
        w = sdf_to_weights(sdf, t, torch.tensor(beta))
        assert (w >= 0).all() and (w.sum(-1) <= 1 + 1e-6).all()


def test_sample_depths_sorted_and_in_range():
    torch.manual_seed(0)
    d = torch.tensor([0.0, 1.0, 3.0])
    t = sample_depths(d, 12, 8, 0.05, 0.1, 6.0, TR)
    assert t.shape == (3, 20) and (t[:, 1:] >= t[:, :-1]).all()
    assert float(t[0].max()) <= 6.0 and float(t[0].min()) >= 0.1
    near_surface = ((t[2] - 3.0).abs() <= 0.05).sum()
    assert int(near_surface) >= 8 and float(t[1].max()) <= 1.0 + TR + 1e-6


@pytest.mark.parametrize("guided", [True, False])
def test_plane_renders_at_its_depth(guided):
    torch.manual_seed(0)
    n_strat = 16 if guided else 256
    r = Renderer(n_strat, 8 if guided else 0, 0.05, 0.1, 4.0, TR, beta_init=0.005, beta_min=1e-3)
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    uv = torch.rand(200, 2) * torch.tensor([64.0, 48.0])
    o, d = pixel_rays(uv, K, torch.eye(4))
    depth = torch.full((200,), 2.0) if guided else torch.zeros(200)
    rb = r.render(plane_query(2.0), o, d, depth, perturb=False)
    assert (rb.out.acc <= 1 + 1e-6).all() and (rb.out.acc > 0.98).all()
    assert (rb.out.depth - 2.0).abs().max() < 0.01
    torch.testing.assert_close(
        rb.out.rgb, torch.tensor([0.2, 0.5, 0.8]).expand(200, 3), atol=0.02, rtol=0
    )


def test_render_image_shapes():
    r = Renderer(8, 4, 0.05, 0.1, 4.0, TR, beta_init=0.005, beta_min=1e-3)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    out = r.render_image(plane_query(1.5), K, torch.eye(4), torch.full((12, 16), 1.5), chunk=50)
    assert out.rgb.shape == (12, 16, 3) and out.depth.shape == (12, 16)
    assert np.allclose(out.depth.numpy(), 1.5, atol=0.01)


def test_sdf_losses_zero_for_exact_field_and_positive_otherwise():
    t = torch.linspace(0.2, 2.1, 50).expand(4, 50)
    depth = torch.full((4,), 2.0)
    exact = ((depth[:, None] - t) / TR).clamp(-1, 1)
    mid, tail, free = sdf_losses(exact, t, depth, TR)
    assert float(mid) < 1e-10 and float(tail) < 1e-10 and float(free) < 1e-10
    mid, tail, free = sdf_losses(torch.zeros_like(t), t, depth, TR)
    assert float(free) == pytest.approx(1.0) and float(tail) > 0


def test_mapping_loss_gradients_reach_beta():
    r = Renderer(8, 4, 0.05, 0.1, 4.0, TR, beta_init=0.02, beta_min=1e-3)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    o, d = pixel_rays(torch.rand(30, 2) * 10, K, torch.eye(4))
    depth = torch.full((30,), 1.0)
    rb = r.render(plane_query(1.0), o, d, depth)
    w = LossWeights(5, 0.1, 200, 30, 5, TR)
    loss, terms = mapping_loss(rb, torch.full((30, 3), 0.5), depth, w)
    loss.backward()
    assert r.log_beta.grad is not None and terms.total == pytest.approx(float(loss.detach()))


def test_sample_depths_jitter_draws_the_given_generator_alone():
    """Equal seeds give equal depths whatever else draws torch's global RNG meanwhile, which
    sample_depths leaves as it was; another seed gives other depths."""
    d = torch.tensor([0.0, 1.0, 3.0])

    def t_of(seed: int) -> torch.Tensor:
        return sample_depths(
            d, 12, 8, 0.05, 0.1, 6.0, TR, generator=torch.Generator().manual_seed(seed)
        )

    torch.manual_seed(0)
    a = t_of(5)
    torch.rand(1000)  # another user of the global RNG
    state = torch.get_rng_state()
    b = t_of(5)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a, b) and not torch.equal(a, t_of(6))
