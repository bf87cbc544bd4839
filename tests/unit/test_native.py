"""The C kernels of the field encodings (mcnd/field/native.c) against the torch code."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from mcnd.config import FieldConfig
from mcnd.field import native
from mcnd.field.bounds import Box
from mcnd.field.decoders import mlp, mlp_split
from mcnd.field.hashgrid import HashGrid, hash_encode, hash_encode_naive
from mcnd.field.hybrid import make_field
from mcnd.field.oneblob import oneblob
from mcnd.field.triplane import TriPlane, _TriPlaneSample

needs_cc = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


@pytest.fixture
def lib(tmp_path, monkeypatch):
    monkeypatch.setenv("MCND_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("MCND_NATIVE", raising=False)
    native.kernels.cache_clear()
    k = native.kernels()
    yield k
    native.kernels.cache_clear()


def _grid(levels, log2, F=2, base=4, finest=64) -> HashGrid:
    torch.manual_seed(0)
    g = HashGrid(levels, log2, F, base, finest)
    with torch.no_grad():
        g.table.normal_()
    return g


@needs_cc
@pytest.mark.parametrize("levels, log2, F", [(4, 10, 2), (6, 12, 1), (1, 8, 2), (3, 7, 4)])
def test_native_hash_equals_naive_values_and_table_gradient(lib, levels, log2, F):
    assert lib is not None
    g = _grid(levels, log2, F)
    if levels > 1:
        assert bool(g.dense.any()) and not bool(g.dense.all())  # both index kinds
    x = torch.rand(3000, 3, generator=torch.Generator().manual_seed(1)) * 2.2 - 1.1
    x = x.clamp(-1, 1)
    a = hash_encode_naive(x, g.table, g.res, g.dense)
    w = torch.randn(a.shape, generator=torch.Generator().manual_seed(2))
    (ga,) = torch.autograd.grad((a * w).sum(), [g.table])
    b = hash_encode(x, g.table, g.res, g.dense)  # no point gradient: the C kernels
    assert b.grad_fn is not None and "Native" in type(b.grad_fn).__name__
    (gb,) = torch.autograd.grad((b * w).sum(), [g.table])
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-4)


@needs_cc
@pytest.mark.parametrize("F", [2, 3])
def test_native_hash_blocks_give_each_point_its_own_value(lib, F):
    """The kernels work on blocks of points (BLK = 64 in native.c): batches of any length
    (partial blocks, a point alone) give each point the same bits, forward and table
    gradient (one point's gradient alone = the batch's with the other rows' gradient 0)."""
    g = _grid(5, 9, F)
    x = torch.rand(200, 3, generator=torch.Generator().manual_seed(4)) * 2 - 1
    t, res, dense = g.table.detach(), g.res, g.dense
    full = native.hash_forward(lib, x, t, res, dense)
    for n in (1, 63, 64, 65, 129):
        assert torch.equal(native.hash_forward(lib, x[:n], t, res, dense), full[:n])
    for i in (0, 63, 64, 130, 199):
        alone = native.hash_forward(lib, x[i : i + 1], t, res, dense)
        assert torch.equal(alone, full[i : i + 1])
        go = torch.zeros_like(full)
        go[i] = torch.linspace(-1, 1, full.shape[1])
        gb = native.hash_backward(lib, x, go, tuple(t.shape), res, dense)
        ga = native.hash_backward(lib, x[i : i + 1], go[i : i + 1], tuple(t.shape), res, dense)
        assert torch.equal(ga, gb) and bool(ga.abs().sum() > 0)


@needs_cc
def test_native_hash_is_not_used_where_points_need_a_gradient(lib):
    g = _grid(4, 10)
    x = (torch.rand(200, 3) * 2 - 1).requires_grad_()
    y = hash_encode(x, g.table, g.res, g.dense)
    assert "Native" not in type(y.grad_fn).__name__
    (gx,) = torch.autograd.grad(y.sum(), [x])
    assert gx.abs().sum() > 0


@needs_cc
def test_native_plane_gradient_equals_torch(lib, monkeypatch):
    torch.manual_seed(3)
    tp = TriPlane((9, 7, 5), 6)
    x = torch.rand(4000, 3) * 2.4 - 1.2  # some outside: clamped to the border
    g = torch.randn(4000, 6)

    def grads():
        out = _TriPlaneSample.apply(x, tp.xy, tp.xz, tp.yz)
        return torch.autograd.grad((out * g).sum(), [tp.xy, tp.xz, tp.yz])

    fast = grads()
    monkeypatch.setenv("MCND_NATIVE", "0")
    native.kernels.cache_clear()
    assert native.kernels() is None
    ref = grads()
    for a, b in zip(fast, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@needs_cc
def test_native_triplane_forward_equals_grid_sample(lib, monkeypatch):
    torch.manual_seed(6)
    tp = TriPlane((9, 7, 5), 6)
    x = torch.rand(4000, 3) * 2.4 - 1.2  # some outside: the border
    x[:3] = torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1.0, -1.0, 0.0]])  # corners
    fast = _TriPlaneSample.apply(x, tp.xy, tp.xz, tp.yz)
    monkeypatch.setenv("MCND_NATIVE", "0")
    native.kernels.cache_clear()
    ref = _TriPlaneSample.apply(x, tp.xy, tp.xz, tp.yz)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)


def test_without_a_compiler_the_torch_code_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("MCND_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("PATH", str(tmp_path))  # neither cc nor gcc
    native.kernels.cache_clear()
    try:
        with pytest.raises(RuntimeError):
            native.build(tmp_path / "out")
        assert native.kernels() is None
        g = _grid(3, 8)
        x = torch.rand(100, 3) * 2 - 1
        y = hash_encode(x, g.table, g.res, g.dense)
        torch.testing.assert_close(y, hash_encode_naive(x, g.table, g.res, g.dense))
    finally:
        native.kernels.cache_clear()


@needs_cc
def test_build_is_cached_by_source(tmp_path):
    a = native.build(tmp_path)
    mtime = a.stat().st_mtime_ns
    assert native.build(tmp_path) == a and a.stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == [a.name]  # no temp file left


def test_mlp_split_equals_the_concatenated_input():
    torch.manual_seed(4)
    net = mlp(10, 8, 3)
    fixed, rest = torch.randn(50, 4), torch.randn(50, 6, requires_grad=True)
    a = mlp_split(net, fixed, rest)
    b = net(torch.cat([fixed, rest], -1))
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    ga = torch.autograd.grad(a.sum(), [rest, *net.parameters()])
    gb = torch.autograd.grad(b.sum(), [rest, *net.parameters()])
    for u, v in zip(ga, gb, strict=True):
        torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(mlp_split(net, None, torch.cat([fixed, rest], -1)), b)


def _reference_field(f, x):
    """The field as it read before mlp_split: one concatenated input per decoder, columns
    [blob, tri geo, grid geo] and [blob, z, tri colour, grid colour, tri geo, grid geo]."""
    blob = oneblob(x, f.bins)
    tg, gg = f.tri_geo(x), f.grid_geo(x)
    out = f.geo.net(torch.cat([blob, tg, gg], -1))
    z = out[:, 1:]
    col = f.col.net(torch.cat([blob, z, f.tri_col(x), f.grid_col(x), tg, gg], -1))
    return torch.tanh(out[:, 0]), torch.sigmoid(col)


def test_field_reads_its_parameters_as_before():
    """State dicts written before load into the same answers: the decoders' first layers
    keep their (hidden, in_dim) weights and column order."""
    torch.manual_seed(5)
    f = make_field(FieldConfig(), Box(np.zeros(3), np.array([1.0, 0.8, 0.6])))
    with torch.no_grad():
        for p in f.parameters():
            p.normal_(0, 0.3)
    x = torch.rand(300, 3) * 2 - 1
    sdf, rgb = _reference_field(f, x)
    out = f(x)
    torch.testing.assert_close(out.sdf, sdf, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.rgb, rgb, rtol=1e-5, atol=1e-6)
    mask = torch.rand(300) > 0.5
    masked = f(x, color_mask=mask)
    torch.testing.assert_close(masked.rgb[mask], rgb[mask], rtol=1e-5, atol=1e-6)
    assert bool((masked.rgb[~mask] == 0).all())


@needs_cc
def test_native_kernels_stay_in_range_on_nan_and_inf_points(lib):
    """A NaN or infinite point reads and writes inside the tables (as the border)."""
    g = _grid(4, 10)
    x = torch.rand(64, 3) * 2 - 1
    x[:8] = float("nan")
    x[8:16] = float("inf")
    x[16:24] = -float("inf")
    y = native.hash_forward(lib, x, g.table, g.res, g.dense)
    assert torch.isfinite(y).all()
    grad = native.hash_backward(lib, x, torch.ones_like(y), tuple(g.table.shape), g.res, g.dense)
    assert torch.isfinite(grad).all()
    assert float(grad.sum()) == pytest.approx(64 * g.table.shape[0] * g.table.shape[2], rel=1e-5)
    gp = native.plane_backward(lib, x, 0, 1, torch.ones(64, 3), 5, 7)
    assert torch.isfinite(gp).all() and float(gp.sum()) == pytest.approx(64 * 3, rel=1e-5)
    planes = [torch.ones(1, 3, 5, 7), torch.ones(1, 3, 6, 7), torch.ones(1, 3, 6, 5)]
    out = native.triplane_forward(lib, x, planes, ((0, 1), (0, 2), (1, 2)))
    torch.testing.assert_close(out, torch.full((64, 3), 3.0))
