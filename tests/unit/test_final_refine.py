"""The end-of-run refinement (mapping.final_iters): every submap from all keyframes."""

from __future__ import annotations

import torch
from pipeline_fixtures import two_box_pipeline

from mcnd.agent.pipeline import Pipeline
from mcnd.render.rays import pixel_rays


def _pipe(*overrides: str) -> Pipeline:
    pipe = two_box_pipeline(*overrides)
    pipe._mapped_submaps.update({0, 1})
    return pipe


def _params(pipe: Pipeline, k: int) -> list[torch.Tensor]:
    return [p.detach().clone() for p in pipe.chain.fields[k].parameters()]


def _moved(before: list[torch.Tensor], pipe: Pipeline, k: int) -> bool:
    after = pipe.chain.fields[k].parameters()
    return not all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_final_refine_trains_every_submap_and_restores_the_steps(one_thread):
    """train_local is on, but the refinement has no current frame: both boxes are trained
    from their keyframes; the optimisers' step sizes are back afterwards; a new version."""
    torch.manual_seed(0)
    pipe = _pipe("mapping.final_iters=3", "mapping.final_lr_scale=0.5")
    lrs = [[g["lr"] for g in pipe.mapper._optimizer(k).param_groups] for k in (0, 1)]
    b0, b1 = _params(pipe, 0), _params(pipe, 1)
    v = pipe.field_version()
    res = pipe.final_refine()
    assert res is not None and res.iters == 3 and res.loss is not None
    assert _moved(b0, pipe, 0) and _moved(b1, pipe, 1)
    assert [[g["lr"] for g in pipe.mapper._optimizer(k).param_groups] for k in (0, 1)] == lrs
    assert pipe.field_version() == v + 1
    assert pipe.report()["final_refine"]["iters"] == 3


def test_final_refine_lr_scale_zero_moves_nothing_and_zero_iters_is_off(one_thread):
    torch.manual_seed(0)
    pipe = _pipe("mapping.final_iters=2", "mapping.final_lr_scale=0")
    b0 = _params(pipe, 0)
    assert pipe.final_refine() is not None
    assert not _moved(b0, pipe, 0)  # the scale reaches the encoders and decoders
    off = _pipe("mapping.final_iters=0")
    v = off.field_version()
    assert off.final_refine() is None and off.field_version() == v
    assert off.report()["final_refine"] is None


def _fake_field(pipe: Pipeline, ball: bool) -> None:
    """The floor z = 0 (sdf in truncation units, + above) and, with ball, a 0.15 m ball
    at (0, 0, 0.5) floating between keyframe 0's camera (x 0, 1 m up) and the floor."""
    from types import SimpleNamespace

    def query(x, submap=None, with_color=True, color_mask=None, train=None):
        sdf = x[:, 2] / 0.1
        if ball:
            c = torch.tensor([0.0, 0.0, 0.5])
            sdf = torch.minimum(sdf, ((x - c).norm(dim=-1) - 0.15) / 0.1)
        return SimpleNamespace(sdf=sdf.clamp(-1, 1))

    pipe.chain.query = query


def test_floater_pixels_are_where_the_first_surface_is_in_front_of_the_depth(one_thread):
    """The ball is 0.35-0.65 m in front of the 1 m depth of the pixels that look at it:
    those pixels of keyframes 0 and 1 (over it) are floater pixels, none of keyframes 2, 3
    (4 m away), the centre pixel of keyframe 0 is one; without the ball there are none."""
    pipe = _pipe("mapping.final_iters=1")
    _fake_field(pipe, ball=False)
    assert len(pipe.mapper.floater_pixels(0.05)) == 0
    _fake_field(pipe, ball=True)
    hard = pipe.mapper.floater_pixels(0.05)
    assert len(hard) > 0 and set(hard[:, 0].tolist()) <= {0, 1}
    uv, _ = pipe.store.sample_pixels()
    o, d = pixel_rays(uv, pipe.mapper.K, pipe.store.poses_tensor()[0])
    # rays of keyframe 0 through the ball's middle (a chord > the 0.25 m sample step): all found
    t = ((torch.tensor([0.0, 0.0, 0.5]) - o) * d).sum(-1) / (d * d).sum(-1)
    miss = (o + t[:, None] * d - torch.tensor([0.0, 0.0, 0.5])).norm(dim=-1)
    inside = set((miss < 0.05).nonzero()[:, 0].tolist())
    assert inside and inside <= set(hard[hard[:, 0] == 0][:, 1].tolist())
    # every 3rd row and column (of the 7 x 10 grid): those rows' and columns' floater pixels,
    # as indices into the whole grid
    h, w = pipe.store._sgrid_hw
    on_sub = {int(p) for p in hard[:, 1] if (p // w) % 3 == 0 and (p % w) % 3 == 0}
    third = pipe.mapper.floater_pixels(0.05, step=3)
    assert on_sub and {int(p) for p in third[:, 1]} == on_sub and len(third) < len(hard)


def test_refine_draws_hard_frac_of_its_rays_from_the_hard_pixels(one_thread):
    """mapping.rays=64, final_hard_frac 0.25: 16 rays an iteration are the given pixels,
    48 uniform; the hard list is dropped afterwards; final_refine reports the count."""
    torch.manual_seed(0)
    pipe = _pipe("mapping.final_iters=2", "mapping.final_hard_frac=0.25")
    calls = {"sample": [], "pixels": []}
    sample, pixels = pipe.store.sample, pipe.store.pixels
    pipe.store.sample = lambda n, *a: calls["sample"].append(n) or sample(n, *a)
    pipe.store.pixels = lambda s, p: calls["pixels"].append((s, p)) or pixels(s, p)
    hard = torch.tensor([[2, 5], [3, 7]])
    res = pipe.mapper.refine(2, 0.5, hard, 0.25)
    assert res.iters == 2 and calls["sample"] == [48, 48] and len(calls["pixels"]) == 2
    for s, p in calls["pixels"]:
        pairs = set(zip(s.tolist(), p.tolist(), strict=True))
        assert len(s) == 16 and pairs <= {(2, 5), (3, 7)}
    pipe.mapper.map(None, None, 1)  # the hard list is not kept for later mapping
    assert calls["sample"][-1] == 64 and len(calls["pixels"]) == 2
    pipe.mapper.refine(1, 0.5)  # no hard list: all uniform
    assert calls["sample"][-1] == 64 and len(calls["pixels"]) == 2
    pipe.mapper.floater_pixels = lambda margin, step=1: hard
    pipe.final_refine()
    assert pipe.report()["final_refine"]["hard_rays"] == 2 and calls["sample"][-1] == 48


def test_final_rays_sets_the_refinements_rays_and_nothing_else(one_thread):
    """mapping.rays=64 (the fixture's), final_rays 256: final_refine draws 256 keyframe rays
    an iteration (192 uniform + 64 hard at final_hard_frac 0.25) and reports 256; a later
    map() and refine() without it draw 64 again; final_rays 0 keeps mapping.rays."""
    torch.manual_seed(0)
    pipe = _pipe("mapping.final_iters=2", "mapping.final_rays=256", "mapping.final_hard_frac=0.25")
    calls = []
    sample = pipe.store.sample
    pipe.store.sample = lambda n, *a: calls.append(n) or sample(n, *a)
    pipe.mapper.floater_pixels = lambda margin, step=1: torch.tensor([[2, 5], [3, 7]])
    assert pipe.final_refine().iters == 2
    assert calls == [192, 192] and pipe.report()["final_refine"]["rays"] == 256
    pipe.mapper.map(None, None, 1)
    pipe.mapper.refine(1, 0.5)
    assert calls[2:] == [64, 64]
    off = _pipe("mapping.final_iters=1", "mapping.final_rays=0")
    got = []
    sample0 = off.store.sample
    off.store.sample = lambda n, *a: got.append(n) or sample0(n, *a)
    # no hard rays, whatever floaters the fresh field's initialisation happens to have
    off.mapper.floater_pixels = lambda margin, step=1: torch.zeros(0, 2, dtype=torch.int64)
    off.final_refine()
    assert got == [64] and off.report()["final_refine"]["rays"] == 64
