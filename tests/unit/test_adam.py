"""mcnd.mapping.adam.Adam against torch.optim.Adam: the same bits, step after step."""

import pytest
import torch

from mcnd.mapping.adam import Adam


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(64, 8, generator=g).requires_grad_(),
        torch.randn(5, generator=g).requires_grad_(),
        torch.randn(3, 4, generator=g).requires_grad_(),
    ]


def _grads(step: int, params: list[torch.Tensor]) -> None:
    """Deterministic gradients; the third tensor gets none at odd steps (Adam skips it)."""
    g = torch.Generator().manual_seed(100 + step)
    for i, p in enumerate(params):
        p.grad = None if (i == 2 and step % 2) else torch.randn(p.shape, generator=g)


def _groups(params, lr_dec: float, lr_enc: float):
    return [{"params": params[:1], "lr": lr_dec}, {"params": params[1:], "lr": lr_enc}]


@pytest.mark.parametrize("fused", [True, False])
def test_adam_matches_torch_bit_for_bit(fused):
    a, b = _params(0), _params(0)
    ours = Adam(_groups(a, 1e-3, 1e-2), betas=(0.9, 0.99), fused=fused)
    theirs = torch.optim.Adam(_groups(b, 1e-3, 1e-2), betas=(0.9, 0.99), fused=fused)
    for step in range(12):
        _grads(step, a)
        _grads(step, b)
        ours.step()
        theirs.step()
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y), f"step {step}"
    ours.zero_grad()
    assert all(p.grad is None for p in a)


def test_state_dict_resumes_the_same_run_and_loads_torch_state():
    ref = _params(1)
    opt = Adam(ref, lr=5e-3, fused=True)
    for step in range(8):  # the uninterrupted run
        _grads(step, ref)
        opt.step()

    for make_first in (
        lambda p: Adam(p, lr=5e-3, fused=True),
        lambda p: torch.optim.Adam(p, lr=5e-3, fused=True),  # a resume file of before
    ):
        p = _params(1)
        first = make_first(p)
        for step in range(4):
            _grads(step, p)
            first.step()
        sd = first.state_dict()
        q = [x.detach().clone().requires_grad_() for x in p]  # the restored parameters
        second = Adam(q, lr=5e-3, fused=True)
        second.load_state_dict(sd)
        for step in range(4, 8):
            _grads(step, q)
            second.step()
        for x, y in zip(q, ref, strict=True):
            assert torch.equal(x, y)


def test_load_state_dict_refuses_other_shapes():
    p = _params(0)
    _grads(0, p)
    opt = Adam(p, lr=1e-3)
    opt.step()
    other = Adam([torch.zeros(2, requires_grad=True)] * 3, lr=1e-3)
    with pytest.raises(ValueError, match="shape"):
        other.load_state_dict(opt.state_dict())
    with pytest.raises(ValueError, match="groups"):
        Adam(p[:2], lr=1e-3).load_state_dict(opt.state_dict())


def test_warmup_matches_a_linear_lambda_schedule():
    a, b = _params(2), _params(2)
    ours = Adam(a, lr=1e-2, warmup_steps=4)
    theirs = torch.optim.Adam(b, lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(theirs, lambda k: min(1.0, (k + 1) / 4))
    for step in range(7):
        assert ours.param_groups[0]["lr"] == theirs.param_groups[0]["lr"]
        _grads(step, a)
        _grads(step, b)
        ours.step()
        theirs.step()
        sched.step()
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y), f"step {step}"


def test_lr_scaled_steps_at_the_scaled_rate_and_restores_it():
    a, b = _params(2), _params(2)
    ours = Adam([{"params": a[:1], "lr": 1e-2}, {"params": a[1:], "lr": 4e-3}], warmup_steps=3)
    ref = Adam([{"params": b[:1], "lr": 5e-3}, {"params": b[1:], "lr": 2e-3}], warmup_steps=3)
    _grads(0, a)
    _grads(0, b)
    with ours.lr_scaled(0.5):
        assert [g["lr"] for g in ours.param_groups] == [g["lr"] for g in ref.param_groups]
        ours.step()
        ref.step()
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert [g["initial_lr"] for g in ours.param_groups] == [1e-2, 4e-3]
    assert ours.param_groups[0]["lr"] == pytest.approx(1e-2 * 2 / 3)  # the warm-up goes on
    assert ours.calls == 1 and len(ours.state) == len(a)  # the moments are kept
