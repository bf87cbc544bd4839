"""Encodings: shapes, gradients; the fast hash grid equals the naive one; sphere SDF mesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcnd.config import FieldConfig
from mcnd.errors import InputError
from mcnd.field.bounds import (
    Box,
    blend_weights,
    box_for_points,
    box_from_frame,
    box_from_list,
    uncovered,
)
from mcnd.field.hashgrid import HashGrid, hash_encode, hash_encode_naive, level_resolutions
from mcnd.field.hybrid import SubmapChain, make_field
from mcnd.field.oneblob import EXP_MIN, oneblob
from mcnd.field.triplane import TriPlane
from mcnd.mesh.extract import extract_mesh
from mcnd.types import Intrinsics


def _grid(levels=4, log2=10, F=2, base=4, finest=64) -> HashGrid:
    torch.manual_seed(0)
    g = HashGrid(levels, log2, F, base, finest).double()
    with torch.no_grad():
        g.table.normal_()
    return g


def test_level_resolutions_geometric():
    r = level_resolutions(8, 16, 512)
    assert (
        r[0] == 16 and abs(r[-1] - 512) <= 1 and all(a < b for a, b in zip(r, r[1:], strict=False))
    )


@pytest.mark.parametrize("levels, log2", [(4, 10), (6, 12), (1, 8)])
def test_fast_hash_equals_naive_values_and_gradients(levels, log2):
    g = _grid(levels, log2)
    if levels > 1:
        assert bool(g.dense.any()) and not bool(g.dense.all())  # both index kinds
    x = (torch.rand(700, 3, dtype=torch.float64) * 2.2 - 1.1).requires_grad_()
    a = hash_encode_naive(x, g.table, g.res, g.dense)
    b = hash_encode(x, g.table, g.res, g.dense)
    assert a.shape == b.shape == (700, levels * 2)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    w = torch.randn_like(a)
    ga = torch.autograd.grad((a * w).sum(), [x, g.table])
    gb = torch.autograd.grad((b * w).sum(), [x, g.table])
    torch.testing.assert_close(ga[1], gb[1], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ga[0], gb[0], rtol=1e-9, atol=1e-9)


def test_fast_hash_gradcheck():
    g = _grid(3, 9, 2, 4, 32)
    x = (torch.rand(20, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()
    table = g.table.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x, t: hash_encode(x, t, g.res, g.dense), (x, table))


def test_hash_collisions_are_real():
    g = _grid(2, 6, 1, 16, 64)  # 64 entries, far fewer than the finest grid's vertices
    assert not bool(g.dense[-1])
    x = torch.rand(5000, 3, dtype=torch.float64) * 2 - 1
    assert hash_encode(x, g.table, g.res, g.dense).shape == (5000, 2)


@pytest.mark.gpu
def test_fast_hash_on_cuda():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    g = _grid().cuda()
    x = (torch.rand(300, 3, dtype=torch.float64, device="cuda") * 2 - 1).requires_grad_()
    a = hash_encode_naive(x, g.table, g.res, g.dense)
    b = hash_encode(x, g.table, g.res, g.dense)
    torch.testing.assert_close(a, b)
    ga = torch.autograd.grad(a.sum(), g.table)[0]
    gb = torch.autograd.grad(b.sum(), g.table)[0]
    torch.testing.assert_close(ga, gb)


def test_oneblob_shape_and_peak():
    x = torch.tensor([[-1.0, 0.0, 1.0]])
    e = oneblob(x, 16)
    assert e.shape == (1, 48)
    assert int(e[0, :16].argmax()) == 0 and int(e[0, 16:32].argmax()) in (7, 8)
    assert int(e[0, 32:].argmax()) == 15


def test_oneblob_far_bins_are_zero_and_the_rest_exact():
    """Bins whose exp argument is below EXP_MIN (the CPU's slow exp range) are exactly 0;
    the others equal the float64 Gaussian to float32 rounding; both paths (in place, and
    with a point gradient) agree, and the gradient is the analytic one."""
    torch.manual_seed(3)
    x = torch.rand(4000, 3) * 2 - 1
    e = oneblob(x, 16)
    u = ((x.double() + 1) * 0.5).clamp(0, 1)
    d = (u[..., None] - (torch.arange(16, dtype=torch.float64) + 0.5) / 16) * 16
    a = (-0.5 * d * d).reshape(4000, -1)
    far = a < EXP_MIN
    assert int(far.sum()) > 1000  # the test sees the slow range
    assert bool((e[far] == 0).all())
    ref = a.exp()
    keep = a > -60.0
    torch.testing.assert_close(e[keep].double(), ref[keep], rtol=3e-5, atol=0.0)
    assert float((e.double() - ref)[~keep].abs().max()) < 1e-26  # the tiny rest
    xg = x[:300].clone().requires_grad_()
    eg = oneblob(xg, 16)
    torch.testing.assert_close(eg.detach(), e[:300], rtol=0.0, atol=0.0)
    (g,) = torch.autograd.grad((eg * torch.linspace(-1, 1, 48)).sum(), xg)
    dd = d[:300].reshape(300, 3, 16)
    w = torch.linspace(-1, 1, 48, dtype=torch.float64).reshape(3, 16)
    inside = ((x[:300] > -1) & (x[:300] < 1)).double()
    g_ref = (ref[:300].reshape(300, 3, 16) * -dd * 8 * w).sum(-1) * inside
    torch.testing.assert_close(g.double(), g_ref, rtol=1e-4, atol=1e-6)


def test_triplane_shape_and_gradients():
    torch.manual_seed(0)
    tp = TriPlane((5, 4, 3), 8)
    x = (torch.rand(50, 3) * 2 - 1).requires_grad_()
    y = tp(x)
    assert y.shape == (50, 8)
    y.sum().backward()
    assert tp.xy.grad is not None and tp.xy.grad.abs().sum() > 0
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_triplane_backward_equals_grid_sample_autograd():
    """The own backward gives grid_sample's gradients (planes and points), borders included."""
    import torch.nn.functional as Fn

    torch.manual_seed(0)
    tp = TriPlane((7, 5, 4), 6).double()
    x = torch.rand(300, 3, dtype=torch.float64) * 2 - 1
    x[:20] = x[:20].sign()  # on the box's faces and corners
    x[20:40, 1] = 1.0
    x = x.requires_grad_()
    g = torch.randn(300, 6, dtype=torch.float64)
    ref = 0
    for plane, (a, b) in zip((tp.xy, tp.xz, tp.yz), ((0, 1), (0, 2), (1, 2)), strict=True):
        s = Fn.grid_sample(
            plane, x[:, (a, b)].view(1, 1, -1, 2), "bilinear", "border", align_corners=True
        )
        ref = ref + s[0, :, 0].t()
    want = torch.autograd.grad(ref, [x, tp.xy, tp.xz, tp.yz], g)
    y = tp(x)
    got = torch.autograd.grad(y, [x, tp.xy, tp.xz, tp.yz], g)
    assert torch.allclose(y, ref, atol=1e-12)
    for a, b in zip(got[1:], want[1:], strict=True):
        assert torch.allclose(a, b, atol=1e-10)
    inner = (x.detach().abs() < 1).all(-1)  # grid_sample's point gradient on a face is one-sided
    assert torch.allclose(got[0][inner], want[0][inner], atol=1e-10)
    assert torch.autograd.gradcheck(lambda p: tp(p), (x.detach()[40:60].clone().requires_grad_(),))


def test_triplane_bilinear_at_vertices():
    tp = TriPlane((3, 3, 3), 1)
    with torch.no_grad():
        for p in (tp.xy, tp.xz, tp.yz):
            p.zero_()
        tp.xy[0, 0, 2, 0] = 1.0  # y = +1, x = -1
    tp.requires_grad_(False)
    assert float(tp(torch.tensor([[-1.0, 1.0, 0.3]]))) == pytest.approx(1.0)
    assert float(tp(torch.tensor([[-1.0, 0.5, 0.3]]))) == pytest.approx(0.5)
    assert float(tp(torch.tensor([[-1.0, 0.0, 0.3]]))) == pytest.approx(0.0)


@pytest.mark.parametrize(
    "switch", [{}, {"use_triplane": False}, {"use_hashgrid": False}, {"use_oneblob": False}]
)
def test_hybrid_field_ablations(switch):
    cfg = FieldConfig(**{**vars(FieldConfig.for_preset("cpu")), **switch})
    f = make_field(cfg, Box(np.zeros(3), np.ones(3) * 2))
    x = torch.rand(64, 3) * 2 - 1
    out = f(x)
    assert out.sdf.shape == (64,) and out.rgb.shape == (64, 3)
    assert (out.sdf.abs() <= 1).all() and (out.rgb >= 0).all() and (out.rgb <= 1).all()
    (out.sdf.sum() + out.rgb.sum()).backward()
    assert all(p.grad is not None for p in f.geo.parameters())
    m = torch.rand(64) > 0.5
    part = f(x, color_mask=m)
    torch.testing.assert_close(part.rgb[m], out.rgb[m])
    assert (part.rgb[~m] == 0).all()


def test_colour_mask_gives_the_gradients_of_the_masked_rows():
    # the colour mask's row gathers (index_select) and scatter back (index_copy): the
    # parameters' gradients are those of the full forward with the unmasked rows' colour
    # left out of the loss (torch's CPU kernels; the C kernels are tested in test_native)
    torch.manual_seed(0)
    f = make_field(FieldConfig.for_preset("cpu"), Box(np.zeros(3), np.ones(3) * 2))
    g = torch.Generator().manual_seed(1)
    x = torch.rand(200, 3, generator=g) * 2 - 1
    m = torch.rand(200, generator=g) > 0.6
    w = torch.randn(200, 3, generator=g)

    def grads(loss):
        f.zero_grad(set_to_none=True)
        loss.backward()
        return {n: p.grad.clone() for n, p in f.named_parameters() if p.grad is not None}

    full = f(x)
    a = grads(full.sdf.sum() + (full.rgb[m] * w[m]).sum())
    part = f(x, color_mask=m)
    assert (part.rgb[~m] == 0).all()
    b = grads(part.sdf.sum() + (part.rgb * w).sum())
    assert a.keys() == b.keys() and {"col.net.0.weight", "tri_col.xy", "grid_col.table"} <= a.keys()
    for n in a:
        torch.testing.assert_close(a[n], b[n], rtol=1e-4, atol=1e-6, msg=n)


def test_hybrid_needs_an_encoding():
    cfg = FieldConfig(use_triplane=False, use_hashgrid=False, use_oneblob=False)
    with pytest.raises(InputError):
        make_field(cfg, Box(np.zeros(3), np.ones(3)))


def test_bounds_normalise_and_blend():
    b = box_from_list([0, 0, 0, 2, 4, 6])
    x = torch.tensor([[0.0, 0.0, 0.0], [2.0, 4.0, 6.0], [1.0, 2.0, 3.0]])
    torch.testing.assert_close(b.normalize(x), torch.tensor([[-1.0] * 3, [1.0] * 3, [0.0] * 3]))
    torch.testing.assert_close(b.denormalize(b.normalize(x)), x)
    b2 = box_from_list([1.5, 0, 0, 5, 4, 6])
    x = torch.tensor([[0.5, 2, 3], [4.0, 2, 3], [1.75, 2, 3], [1.9, 2, 3], [9.0, 2, 3]])
    w = blend_weights([b, b2], x, ramp=0.25)
    torch.testing.assert_close(w[:, 0], torch.tensor([1.0, 0.0]))  # deep inside one box only
    torch.testing.assert_close(w[:, 1], torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(w[:, 2], torch.tensor([0.5, 0.5]))  # middle of the overlap
    assert 0 < w[0, 3] < w[1, 3]  # nearer b's face: b2 takes over
    torch.testing.assert_close(w[:, 4], torch.tensor([0.0, 0.0]))  # in no box
    # weights are continuous across b's face at x = 2
    xs = torch.tensor([[2.0 - 1e-4, 2, 3], [2.0 + 1e-4, 2, 3]])
    wf = blend_weights([b, b2], xs, ramp=0.25)
    assert float((wf[:, 0] - wf[:, 1]).abs().max()) < 1e-2
    with pytest.raises(InputError):
        box_from_list([0, 0, 0, 1, 1])
    with pytest.raises(InputError):
        box_from_list([0, 0, 0, 1, -1, 1])


def test_box_from_frame_covers_depth_and_camera():
    intr = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    depth = np.full((24, 32), 3.0, np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 0.0]
    b = box_from_frame(depth, intr, pose, margin=0.1, half_extent=1.0)
    assert b.contains(pose[:3, 3]) and b.hi[2] >= 3.1 - 1e-6 and b.lo[0] <= 0.0


def test_new_box_covers_uncovered_points_with_overlap():
    b = box_from_list([-1, -1, -1, 1, 1, 1])
    pts = np.array([[0.5, 0, 0], [0.95, 0.2, 0.1], [2.5, -0.3, 0.4]])  # a floor leaving b
    out = uncovered([b], pts, shrink=0.1)
    assert out.tolist() == [False, True, True]
    nb = box_for_points(pts[out], np.zeros(3), margin=0.1, overlap=0.5, max_extent=10)
    assert uncovered([b, nb], pts, shrink=0.1).sum() == 0
    assert nb.lo[0] <= 1.0 - 0.5  # reaches into the first box: the two overlap
    small = box_for_points(pts[out], np.array([3.0, 0, 0]), margin=0.1, overlap=0.5, max_extent=1)
    assert np.all(small.extent <= 1 + 1e-9) and small.contains(pts[2])  # keeps the camera side


def test_new_box_beyond_a_face_spans_the_whole_strip():
    """A wall 30 cm beyond the +y face of the box, seen over a third of it: the new box
    holds the whole strip beyond that face (x and z as wide as the box it continues),
    reaches into the old box by `overlap`, and grows outward to min_extent."""
    b = box_from_list([-4, -4, -1, 4, 4, 3])
    x = np.linspace(1.0, 3.5, 20)
    z = np.linspace(0.0, 2.5, 10)
    pts = np.stack(np.meshgrid(x, [4.3], z), -1).reshape(-1, 3)
    nb = box_for_points(pts, np.array([2.0, 1.0, 1.4]), 0.1, 0.5, 10.0, 3.0, continues=b)
    assert nb.lo[0] <= -4 and nb.hi[0] >= 4 and nb.lo[2] <= -1 and nb.hi[2] >= 3
    assert nb.lo[1] == 4.0 - 0.5  # reaches `overlap` into the old box, not more
    assert nb.hi[1] - nb.lo[1] >= 3.0 - 1e-6
    # points beyond the -x face: the strip is along y and z
    pts2 = pts[:, [1, 0, 2]] * np.array([-1, 1, 1])
    nb2 = box_for_points(pts2, np.array([-2.0, 2.0, 1.4]), 0.1, 0.5, 10.0, 3.0, continues=b)
    assert nb2.lo[1] <= -4 and nb2.hi[1] >= 4 and nb2.hi[0] == -4.0 + 0.5


def test_submap_chain_blends_and_round_trips():
    torch.manual_seed(0)
    cfg = FieldConfig.for_preset("cpu")
    chain = SubmapChain(cfg)
    chain.add(box_from_list([0, 0, 0, 2, 2, 2]))
    chain.add(box_from_list([1.8, 0, 0, 4, 2, 2]))
    x = torch.tensor([[0.5, 1, 1], [3.5, 1, 1], [9.0, 1, 1], [1.9, 1, 1]])
    out = chain.query(x)
    torch.testing.assert_close(out.sdf[0], chain.query(x[:1], 0).sdf[0])
    torch.testing.assert_close(out.sdf[1], chain.query(x[1:2], 1).sdf[0])
    assert float(out.sdf[2].detach()) == 1.0  # outside every box: free space
    mid = (chain.query(x[3:], 0).sdf + chain.query(x[3:], 1).sdf) / 2  # middle of the overlap
    torch.testing.assert_close(out.sdf[3:], mid)
    out.sdf[3].backward()  # a blended point trains both submaps
    assert all(any(p.grad is not None for p in f.parameters()) for f in chain.fields)
    state = chain.state()
    assert all(v.dtype == np.float32 for v in state.values())
    other = SubmapChain(cfg)
    other.load_state(state)
    torch.testing.assert_close(other.query(x).sdf, out.sdf)


def test_sphere_sdf_fit_gives_mesh_within_1cm(one_thread):
    torch.manual_seed(0)
    cfg = FieldConfig(
        hash_levels=6,
        hash_log2_size=14,
        hash_finest_m=0.02,
        hash_color_levels=0,
        triplane_cell_m=0.1,
        triplane_channels=8,
    )
    box = Box(np.full(3, -0.5), np.full(3, 0.5))
    field = make_field(cfg, box)
    r, tr = 0.3, 0.1
    opt = torch.optim.Adam(field.parameters(), lr=0.01)
    for _ in range(150):
        x = torch.cat(
            [
                torch.rand(1024, 3) - 0.5,
                torch.nn.functional.normalize(torch.randn(2048, 3), dim=-1)
                * (r + 0.03 * torch.randn(2048, 1)),
            ]
        )
        target = ((x.norm(dim=-1) - r) / tr).clamp(-1, 1)
        loss = ((field.sdf(box.normalize(x)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    mesh = extract_mesh(lambda p: field.sdf(box.normalize(p)), None, box, 0.01)
    rad = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.faces) > 1000
    assert np.abs(rad - r).mean() < 0.01 and np.percentile(np.abs(rad - r), 95) < 0.01


def test_depths_inside_is_each_box_depth_inside():
    from mcnd.field.bounds import depths_inside

    rng = np.random.default_rng(0)
    lo = rng.uniform(-5, 0, (16, 3))
    boxes = [Box(a, a + rng.uniform(0.5, 6, 3)) for a in lo]
    for dtype in (torch.float32, torch.float64):
        x = torch.as_tensor(rng.uniform(-6, 6, (5000, 3)), dtype=dtype)
        ref = torch.stack([b.depth_inside(x) for b in boxes])
        got = depths_inside(boxes, x)
        assert got.dtype == dtype and torch.equal(got, ref)
        assert (got >= 0).any() and (got < 0).any()


def test_chain_query_weighs_only_the_boxes_near_the_points():
    """The blend over the boxes that hold any point equals the blend over all boxes."""
    torch.manual_seed(0)
    chain = SubmapChain(FieldConfig.for_preset("cpu"))
    for x0 in (0.0, 1.5, 3.0, 8.0, 20.0):  # the last two hold none of the points
        chain.add(Box(np.array([x0, 0, 0]), np.array([x0 + 2.0, 2, 2])))
    x = torch.rand(3000, 3) * torch.tensor([5.5, 2.2, 2.2]) - 0.1  # some outside every box
    got = chain.query(x)
    w = blend_weights(chain.boxes, x, chain.blend_m)
    sdf = torch.zeros(len(x))
    rgb = torch.zeros(len(x), 3)
    for k in range(len(chain)):
        idx = (w[k] > 0).nonzero()[:, 0]
        if len(idx):
            out = chain._query_one(k, x[idx], True)
            sdf = sdf.index_add(0, idx, w[k, idx] * out.sdf)
            rgb = rgb.index_add(0, idx, w[k, idx, None] * out.rgb)
    sdf = torch.where(w.sum(0) > 0, sdf, torch.ones_like(sdf))
    assert torch.equal(got.sdf, sdf) and torch.equal(got.rgb, rgb)
    assert (w.sum(0) == 0).any() and (w[3:] == 0).all() and ((w[:3] > 0).sum(0) > 1).any()


def test_segments_hit_is_a_dense_sample_test():
    """segments_hit against sampling each segment densely: random segments and two boxes,
    axis-parallel directions (a zero component) included."""
    from mcnd.field.bounds import segments_hit

    g = torch.Generator().manual_seed(0)
    boxes = [box_from_list([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]),
             box_from_list([2.0, -1.0, 0.5, 3.0, 0.0, 1.5])]  # fmt: skip
    o = torch.rand(400, 3, generator=g, dtype=torch.float64) * 4 - 1
    d = torch.randn(400, 3, generator=g, dtype=torch.float64)
    d[:50, 1:] = 0  # along x only
    t0, t1 = 0.1, torch.rand(400, generator=g, dtype=torch.float64) * 4
    got = segments_hit(boxes, o, d, t0, t1)
    s = torch.linspace(0, 1, 4001, dtype=torch.float64)
    t = t0 + (t1[:, None] - t0).clamp(min=0) * s  # (R, S)
    p = o[:, None] + t[..., None] * d[:, None]
    want = torch.zeros(400, dtype=torch.bool)
    for b in boxes:
        lo_t, hi_t = torch.as_tensor(b.lo), torch.as_tensor(b.hi)
        want |= ((p >= lo_t) & (p <= hi_t)).all(-1).any(-1)
    want &= t1 >= t0
    assert want.sum() > 20 and (~want).sum() > 20
    assert torch.equal(got, want)


def test_building_fields_draws_no_global_rng_and_a_seed_gives_one_field():
    """make_field's initialisation draws its own generator (same seed, same field; another,
    another) and a chain's load_state of a peer's state (fields built, then overwritten)
    leaves torch's global RNG as it was, so the own mapper's draws do not move."""
    cfg = FieldConfig.for_preset("cpu")
    box = box_from_list([0, 0, 0, 2, 2, 2])
    torch.manual_seed(0)
    state = torch.get_rng_state()
    a, b, c = make_field(cfg, box, seed=3), make_field(cfg, box, seed=3), make_field(cfg, box)
    peer = SubmapChain(cfg)
    peer.add(box)
    peer.add(box_from_list([1.8, 0, 0, 4, 2, 2]))
    SubmapChain(cfg).load_state(peer.state())
    assert torch.equal(torch.get_rng_state(), state)
    pa, pb, pc = (list(f.parameters()) for f in (a, b, c))
    assert all(torch.equal(x, y) for x, y in zip(pa, pb, strict=True))
    assert not any(torch.equal(x, y) for x, y in zip(pa, pc, strict=True))


def test_building_a_field_imports_no_symbolic_machinery():
    """make_field builds its layers on the CPU: nn.utils.skip_init (the meta device) would
    import sympy and ~480 modules into every daemon (+35 MB of RSS each, measured)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from mcnd.config import FieldConfig\n"
        "from mcnd.field.bounds import box_from_list\n"
        "from mcnd.field.hybrid import make_field\n"
        "make_field(FieldConfig.for_preset('cpu'), box_from_list([0, 0, 0, 1, 1, 1]), seed=1)\n"
        "print('sympy' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
