"""The end-of-run refinement (mapping.final_iters): every submap from all keyframes."""

from __future__ import annotations

import torch
from pipeline_fixtures import two_box_pipeline

from mcnd.agent.pipeline import Pipeline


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
