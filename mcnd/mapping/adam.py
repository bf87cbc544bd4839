"""Adam, the same arithmetic as torch.optim.Adam without torch.optim.

torch.optim's Optimizer wraps its constructor, step and state_dict in
torch._disable_dynamo, whose first call imports torch._dynamo: 1.1-1.3 s of CPU in
every daemon and every `mcnd run` (more than importing torch itself), for a compiler
the agent never uses. This class calls the same kernels: `torch._fused_adam_` where
fused (one kernel over all tensors of a group), else torch's single-tensor update
step by step, so a run is bit-identical to one with torch.optim.Adam (tests compare
both). Its state_dict has torch.optim's layout, so resume files written with
torch.optim.Adam load. Optional warm-up: the step size ramps linearly up to lr over
the first warmup_steps calls of step() (what LambdaLR(min(1, (k + 1) / n)) did).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import torch


class Adam:
    """Adam with no weight decay, no amsgrad, not maximising (all the agent uses).

    params: tensors, or groups {"params": [...], "lr": ...} (keys not given take the
    defaults); fused: torch._fused_adam_ (float tensors, CPU or CUDA) instead of the
    per-tensor update; warmup_steps: 0 for none."""

    def __init__(
        self,
        params: Iterable[torch.Tensor] | Iterable[dict],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool = False,
        warmup_steps: int = 0,
    ):
        params = list(params)
        if not params:
            raise ValueError("Adam got an empty parameter list")
        groups = params if isinstance(params[0], dict) else [{"params": params}]
        defaults = {"lr": float(lr), "betas": tuple(betas), "eps": float(eps), "fused": fused}
        self.param_groups: list[dict] = []
        for g in groups:
            group = {**defaults, **g, "params": list(g["params"])}
            group["initial_lr"] = group["lr"]
            self.param_groups.append(group)
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        self.warmup_steps = int(warmup_steps)
        self.calls = 0  # step() calls so far (the warm-up's clock)
        self._set_lr()

    def zero_grad(self, set_to_none: bool = True) -> None:
        for g in self.param_groups:
            for p in g["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    def _set_lr(self) -> None:
        """Each group's "lr": the step size of the next step() (the warm-up's ramp)."""
        ramp = 1.0 if self.warmup_steps <= 0 else min(1.0, (self.calls + 1) / self.warmup_steps)
        for g in self.param_groups:
            g["lr"] = g["initial_lr"] * ramp

    @contextmanager
    def lr_scaled(self, scale: float) -> Iterator[None]:
        """Within the block every group steps at scale times its lr (the warm-up ramp
        still applies); the lrs are back as they were after it, the moments kept."""
        saved = [g["initial_lr"] for g in self.param_groups]
        for g in self.param_groups:
            g["initial_lr"] = g["initial_lr"] * scale
        self._set_lr()
        try:
            yield
        finally:
            for g, lr in zip(self.param_groups, saved, strict=True):
                g["initial_lr"] = lr
            self._set_lr()

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter that has a gradient."""
        for g in self.param_groups:
            with_grad = [p for p in g["params"] if p.grad is not None]
            if not with_grad:
                continue
            for p in with_grad:
                if p.grad.is_sparse:
                    raise RuntimeError("Adam: sparse gradients are not supported")
                if p not in self.state:
                    self.state[p] = {
                        "step": torch.zeros((), dtype=torch.float32, device=p.device)
                        if g["fused"]
                        else torch.tensor(0.0, dtype=torch.float32),
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                    }
            st = [self.state[p] for p in with_grad]
            lr, (beta1, beta2) = g["lr"], g["betas"]
            if g["fused"]:
                _fused_update(with_grad, st, lr, beta1, beta2, g["eps"])
            else:
                for p, s in zip(with_grad, st, strict=True):
                    _single_update(p, s, lr, beta1, beta2, g["eps"])
        self.calls += 1
        self._set_lr()

    def state_dict(self) -> dict:
        """torch.optim's layout: {"state": {index: {...}}, "param_groups": [...]} with
        parameters numbered in group order (the tensors are the live state, not copies)."""
        index: dict[int, int] = {}
        groups = []
        for g in self.param_groups:
            ids = []
            for p in g["params"]:
                index.setdefault(id(p), len(index))
                ids.append(index[id(p)])
            groups.append({k: v for k, v in g.items() if k != "params"} | {"params": ids})
        state = {index[id(p)]: s for p, s in self.state.items() if id(p) in index}
        return {"state": state, "param_groups": groups, "calls": self.calls}

    def load_state_dict(self, sd: dict) -> None:
        """Continue from state_dict() (this class's or torch.optim.Adam's) on parameters
        of the same groups and shapes; the moments are copied onto the parameters'
        devices."""
        groups = sd["param_groups"]
        if len(groups) != len(self.param_groups) or any(
            len(a["params"]) != len(b["params"])
            for a, b in zip(groups, self.param_groups, strict=True)
        ):
            raise ValueError("Adam state: its parameter groups do not match this optimiser's")
        by_index = {
            i: p
            for a, b in zip(groups, self.param_groups, strict=True)
            for i, p in zip(a["params"], b["params"], strict=True)
        }
        fused = {id(p): g["fused"] for g in self.param_groups for p in g["params"]}
        self.state = {}
        for i, s in sd["state"].items():
            p = by_index[int(i)]
            if s["exp_avg"].shape != p.shape:
                raise ValueError(f"Adam state: parameter {i} has shape {tuple(p.shape)}")
            step = s["step"].detach().to(torch.float32)
            self.state[p] = {
                "step": step.to(p.device) if fused[id(p)] else step.cpu(),
                "exp_avg": s["exp_avg"].detach().to(p.device, p.dtype).clone(),
                "exp_avg_sq": s["exp_avg_sq"].detach().to(p.device, p.dtype).clone(),
            }
        for a, b in zip(groups, self.param_groups, strict=True):
            b["initial_lr"] = float(a.get("initial_lr", a["lr"]))
        self.calls = int(sd.get("calls", 0))
        self._set_lr()


def _fused_update(params, states, lr: float, beta1: float, beta2: float, eps: float) -> None:
    """torch._fused_adam_ over the tensors of one group, grouped by device and dtype."""
    buckets: dict[tuple, list[int]] = {}
    for i, p in enumerate(params):
        buckets.setdefault((p.device, p.dtype), []).append(i)
    for idx in buckets.values():
        steps = [states[i]["step"] for i in idx]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            [params[i] for i in idx],
            [params[i].grad for i in idx],
            [states[i]["exp_avg"] for i in idx],
            [states[i]["exp_avg_sq"] for i in idx],
            [],
            steps,
            amsgrad=False,
            lr=lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=eps,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


def _single_update(p: torch.Tensor, s: dict, lr: float, beta1: float, beta2: float, eps: float):
    """torch.optim.Adam's per-tensor update (not capturable, not differentiable)."""
    grad = p.grad
    s["step"] += 1
    s["exp_avg"].lerp_(grad, 1 - beta1)
    s["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    step = s["step"].item()
    bias1 = 1 - beta1**step
    bias2_sqrt = (1 - beta2**step) ** 0.5
    denom = (s["exp_avg_sq"].sqrt() / bias2_sqrt).add_(eps)
    p.addcdiv_(s["exp_avg"], denom, value=-(lr / bias1))
