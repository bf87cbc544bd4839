"""Small MLP decoders: geometry -> (SDF in truncation units, feature z); colour -> RGB."""

from __future__ import annotations

import math

import torch
from torch import nn


def linear(in_dim: int, out_dim: int, generator: torch.Generator | None = None) -> nn.Linear:
    """nn.Linear with its default initialisation (weight kaiming-uniform with a = sqrt(5),
    bias U(+-1 / sqrt(in_dim))) drawn from `generator` (None: torch's global RNG, the very
    values of nn.Linear(in_dim, out_dim)). With a generator the layer's own draws at
    construction go to a forked global RNG, restored after (fork_rng): the global RNG is
    not moved. (nn.utils.skip_init would build it without a draw, but it builds on the
    meta device, which imports sympy and ~480 modules: +35 MB of RSS a daemon.)"""
    if generator is None:
        return nn.Linear(in_dim, out_dim)
    with torch.random.fork_rng(devices=[]):
        lin = nn.Linear(in_dim, out_dim)
    with torch.no_grad():
        nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5), generator=generator)
        bound = 1 / math.sqrt(in_dim) if in_dim > 0 else 0.0
        lin.bias.uniform_(-bound, bound, generator=generator)
    return lin


def mlp(
    in_dim: int, hidden: int, out_dim: int, generator: torch.Generator | None = None
) -> nn.Sequential:
    """Two hidden layers of `hidden` units with ReLU, linear output; initialised from
    `generator` (see linear)."""
    return nn.Sequential(
        linear(in_dim, hidden, generator),
        nn.ReLU(inplace=True),
        linear(hidden, hidden, generator),
        nn.ReLU(inplace=True),
        linear(hidden, out_dim, generator),
    )


def mlp_split(net: nn.Sequential, fixed: torch.Tensor | None, rest: torch.Tensor) -> torch.Tensor:
    """net (an `mlp`) on the input columns [fixed, rest], without forming them side by side.

    fixed: (N, a) or None (a = 0): the first a input columns, an encoding without
    parameters (one-blob) whose gradient nobody needs; rest: (N, in_dim - a). The first
    layer is two products into one sum, so backward forms the input gradient of rest
    only (autograd skips fixed's when it needs none), and neither the (N, in_dim) concat
    nor its gradient is built. Equal to net(cat([fixed, rest], -1)) up to float rounding.
    """
    first = net[0]
    if fixed is None or fixed.shape[1] == 0:
        y = first(rest)
    elif rest.shape[1] == 0:
        y = first(fixed)
    else:
        a = fixed.shape[1]
        y = torch.addmm(first.bias, rest, first.weight[:, a:].t())
        y = torch.addmm(y, fixed, first.weight[:, :a].t())
    for i in range(1, len(net)):
        y = net[i](y)
    return y


class GeometryDecoder(nn.Module):
    """[fixed, rest] (N, in_dim) -> sdf (N,) in [-1, 1] (tanh; units of the truncation),
    z (N, feature_dim); the two column groups as in mlp_split."""

    def __init__(
        self,
        in_dim: int,
        hidden: int,
        feature_dim: int,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.feature_dim = feature_dim
        self.net = mlp(in_dim, hidden, 1 + feature_dim, generator)

    def forward(
        self, fixed: torch.Tensor | None, rest: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # split, not out[:, 0] and out[:, 1:]: the backward is one cat of the two gradients
        # instead of two zero-filled (N, 1 + feature_dim) tensors and their sum (same values)
        sdf, z = mlp_split(self.net, fixed, rest).split([1, self.feature_dim], dim=1)
        return torch.tanh(sdf.squeeze(1)), z


class ColorDecoder(nn.Module):
    """[fixed, rest] (N, in_dim) -> rgb (N, 3) in [0, 1] (sigmoid); see mlp_split."""

    def __init__(self, in_dim: int, hidden: int, generator: torch.Generator | None = None):
        super().__init__()
        self.net = mlp(in_dim, hidden, 3, generator)

    def forward(self, fixed: torch.Tensor | None, rest: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(mlp_split(self.net, fixed, rest))
