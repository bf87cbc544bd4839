"""extract_mesh culls views only where marching cubes reads its mask: same mesh."""

import numpy as np
import pytest
import torch
from skimage.measure import marching_cubes

from mcnd.field.bounds import Box
from mcnd.mesh.extract import (
    ObservedHull,
    ViewSet,
    balls_observed,
    extract_mesh,
    observed_mask,
    sign_change_corners,
)


def _sphere_vol(n: int = 24) -> np.ndarray:
    x, y, z = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2
    return np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2) - n / 3 + 0.3 * np.sin(x)


def test_sign_change_corners_keep_marching_cubes_output():
    vol = _sphere_vol()
    rng = np.random.default_rng(0)
    mask = rng.uniform(size=vol.shape) < 0.7  # a culling mask with holes
    v0, f0, _, _ = marching_cubes(vol, 0.0, mask=mask)
    cand = sign_change_corners(vol)
    assert cand.sum() < 0.3 * vol.size  # far fewer voxels to cull
    v1, f1, _, _ = marching_cubes(vol, 0.0, mask=mask & cand)
    np.testing.assert_array_equal(v0, v1)
    np.testing.assert_array_equal(f0, f1)
    # the first corner instead of the last would change the mesh
    first = np.zeros_like(cand)
    first[:-1, :-1, :-1] = cand[1:, 1:, 1:]
    v2, _, _, _ = marching_cubes(vol, 0.0, mask=mask & first)
    assert len(v2) != len(v0) or not np.array_equal(v0, v2)


def _full_mask_mesh(sdf_fn, box, voxel, views, trunc):
    """The reference: every voxel culled by the views (what extract_mesh did before)."""
    axes = [np.arange(lo, hi + 1e-9, voxel) for lo, hi in zip(box.lo, box.hi, strict=True)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    p = torch.as_tensor(g.reshape(-1, 3), dtype=torch.float32)
    vol = sdf_fn(p).numpy().reshape(g.shape[:3])
    m = observed_mask(p, views, trunc).numpy().reshape(g.shape[:3])
    v, f, _, _ = marching_cubes(vol, 0.0, spacing=(voxel,) * 3, mask=m)
    return v + box.lo, f


@pytest.mark.parametrize("seed", [0, 1])
def test_extract_mesh_equals_fully_culled_mesh(seed):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-0.05, 0.05, 3)

    def sdf_fn(p):  # a sphere of 0.3 m in truncation units (0.1 m)
        return ((p - torch.as_tensor(centre, dtype=torch.float32)).norm(dim=-1) - 0.3) / 0.1

    # one camera 1 m in front of the sphere looking at it: the back half is unseen
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[2, 3] = -1.0
    w2c = torch.tensor(np.linalg.inv(c2w)[None], dtype=torch.float32)
    depth = torch.full((1, 30, 40), 0.75)  # roughly the sphere's front, valid everywhere
    views = ViewSet(K, w2c, depth, 1, 0)
    box = Box(np.array([-0.5, -0.5, -0.5]), np.array([0.5, 0.5, 0.5]))
    mesh = extract_mesh(sdf_fn, None, box, 0.025, views, 0.1)
    v_ref, f_ref = _full_mask_mesh(sdf_fn, box, 0.025, views, 0.1)
    assert len(mesh.faces) > 100
    np.testing.assert_allclose(mesh.vertices, v_ref, atol=1e-9)
    np.testing.assert_array_equal(mesh.faces, f_ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_sub_blocks_give_the_same_mesh_for_fewer_sdf_queries(seed):
    """The sub-block level (half-size blocks inside the active ones) evaluates far fewer
    voxels and gives the mesh of every voxel of the active blocks evaluated (sub_near=0),
    here on bumpy spheres at 2 cm with a 10 cm truncation (as the pipeline's)."""
    rng = np.random.default_rng(seed)
    centres = torch.as_tensor(rng.uniform(-0.3, 0.3, (2, 3)), dtype=torch.float32)
    k = torch.as_tensor(rng.uniform(8, 16, 3), dtype=torch.float32)

    def sdf_fn(p):  # two bumpy spheres, in truncation units (0.1 m)
        d = (p[:, None] - centres[None]).norm(dim=-1).min(1).values - 0.25
        return (d + 0.02 * torch.sin(p * k).sum(-1)) / 0.1

    calls = {"points": 0}

    def counted(p):
        calls["points"] += p.shape[0]
        return sdf_fn(p)

    box = Box(np.array([-0.7, -0.7, -0.7]), np.array([0.7, 0.7, 0.7]))
    ref = extract_mesh(counted, None, box, 0.02, sub_near=0.0)
    n_ref, calls["points"] = calls["points"], 0
    mesh = extract_mesh(counted, None, box, 0.02)
    assert len(ref.faces) > 1000
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_array_equal(mesh.faces, ref.faces)
    assert calls["points"] < 0.75 * n_ref, (calls["points"], n_ref)


def test_thin_plate_between_sub_block_corners_is_meshed():
    """A plate 2.6 cm thick parallel to the grid, between two planes of sub-block corners
    (4 cm apart at 2 cm voxels): no corner changes sign, but the sub-blocks' centres lie
    inside it, so it is meshed as with every voxel of the active blocks evaluated."""
    zc = -0.7 + 0.04 * 17 + 0.02  # halfway between two planes of sub-block corners

    def sdf_fn(p):  # the plate and a ball (both about Lipschitz 1), in truncation units
        plate = torch.maximum((p[:, 2] - zc).abs() - 0.013, p[:, :2].abs().max(1).values - 0.3)
        ball = (p - torch.tensor([0.0, 0.0, 0.4])).norm(dim=-1) - 0.15
        return torch.minimum(plate, ball) / 0.1

    box = Box(np.array([-0.7, -0.7, -0.7]), np.array([0.7, 0.7, 0.7]))
    ref = extract_mesh(sdf_fn, None, box, 0.02, sub_near=0.0)
    mesh = extract_mesh(sdf_fn, None, box, 0.02)
    on_plate = np.abs(np.abs(ref.vertices[:, 2] - zc) - 0.013) < 0.01
    assert on_plate.sum() > 1000
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_array_equal(mesh.faces, ref.faces)


def _lexsorted(a: np.ndarray) -> np.ndarray:
    """Rows in lexicographic order of their coordinates rounded to 1e-7 (ties robust to
    rounding: points on one grid plane share x up to the last bits)."""
    k = np.round(a / 1e-7).astype(np.int64)
    return a[np.lexsort(k.T[::-1])]


@pytest.mark.parametrize("layers", [4, 12])
def test_slabs_give_one_welded_surface_equal_to_the_whole_grid(layers):
    """A grid cut into slabs (max_voxels) meshes slab by slab, each SDF call within its
    slab, and welds the shared planes: the same vertices and faces as the whole grid."""
    rng = np.random.default_rng(3)
    centres = torch.as_tensor(rng.uniform(-0.3, 0.3, (2, 3)), dtype=torch.float32)

    def sdf_fn(p):
        d = (p[:, None] - centres[None]).norm(dim=-1).min(1).values - 0.25
        return (d + 0.02 * torch.sin(p * 11.0).sum(-1)) / 0.1

    spans = []

    def spanned(p):
        spans.append(float(p[:, 0].max() - p[:, 0].min()) if len(p) else 0.0)
        return sdf_fn(p)

    box = Box(np.array([-0.7, -0.7, -0.7]), np.array([0.7, 0.7, 0.7]))  # 71^3 voxels at 2 cm
    ref = extract_mesh(sdf_fn, None, box, 0.02)
    mesh = extract_mesh(spanned, None, box, 0.02, max_voxels=71 * 71 * layers)
    assert max(spans) <= layers * 0.02 + 1e-6  # every query stayed within one slab
    assert len(ref.faces) > 1000
    assert len(mesh.vertices) == len(ref.vertices)  # the planes' vertices welded, once each
    assert len(mesh.faces) == len(ref.faces)
    np.testing.assert_allclose(_lexsorted(mesh.vertices), _lexsorted(ref.vertices), atol=1e-6)
    cm, cr = (m.vertices[m.faces].mean(1) for m in (mesh, ref))
    np.testing.assert_allclose(_lexsorted(cm), _lexsorted(cr), atol=1e-6)
    # welded: no two vertices at one point
    assert len(np.unique(np.round(mesh.vertices / 1e-6), axis=0)) == len(mesh.vertices)


def _room(p: torch.Tensor) -> torch.Tensor:
    """A 2 m cube room seen from inside (walls at |x_i| = 1; positive inside), a ball on
    its floor and a ball outside it, behind a wall (no camera sees it), in truncation
    units (0.1 m)."""
    walls = (1.0 - p.abs()).min(-1).values
    inner = (p - torch.tensor([0.3, -0.2, -0.7])).norm(dim=-1) - 0.3
    outer = (p - torch.tensor([1.45, 0.1, 0.0])).norm(dim=-1) - 0.3
    return torch.minimum(torch.minimum(walls, inner), outer) / 0.1


def _room_views(n: int = 6, w: int = 32, h: int = 24) -> ViewSet:
    """n cameras at the room's centre turning about z, depth of the walls (the ball left
    out: the depth test only has to keep what the walls let through)."""
    f = 16.0
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(jj - K[0, 2].item()) / f, (ii - K[1, 2].item()) / f, np.ones_like(jj)], -1)
    w2c, depth = [], []
    for a in np.linspace(0, np.pi, n, endpoint=False):
        c2w = np.eye(4)
        # camera z along (cos a, sin a, 0), camera y down (world -z)
        fwd, down = np.array([np.cos(a), np.sin(a), 0.0]), np.array([0.0, 0.0, -1.0])
        c2w[:3, :3] = np.stack([np.cross(down, fwd), down, fwd], 1)
        c2w[:3, 3] = [0.1, -0.1, 0.2]
        d = rays @ c2w[:3, :3].T  # world direction of z = 1
        t = np.min((1.0 - np.sign(d) * c2w[:3, 3]) / np.maximum(np.abs(d), 1e-9), -1)
        w2c.append(np.linalg.inv(c2w))
        depth.append(t)  # z = t: the ray's z component is 1
    return ViewSet(
        K,
        torch.tensor(np.stack(w2c), dtype=torch.float32),
        torch.tensor(np.stack(depth), dtype=torch.float32),
        1,
        0,
    )


def test_balls_observed_keeps_every_observed_point():
    """Conservative: a ball holding a point that observed_mask keeps is observed, for
    balls from far smaller than a pixel's footprint to far larger."""
    views = _room_views()
    rng = np.random.default_rng(0)
    pts = torch.as_tensor(rng.uniform(-1.3, 1.3, (20000, 3)), dtype=torch.float32)
    seen = observed_mask(pts, views, 0.1)
    assert 0.2 < seen.float().mean() < 0.8
    for r in (0.005, 0.05, 0.3):  # ~0.1, 1 and 6 pixels at 1 m
        off = rng.normal(size=(len(pts), 3))  # a point of the ball, anywhere in it
        off *= r * 0.999 * rng.uniform(size=(len(pts), 1)) / np.linalg.norm(off, axis=1)[:, None]
        off = torch.as_tensor(off, dtype=torch.float32)
        balls = balls_observed(pts + off, r, views, 0.1)
        assert bool(balls[seen].all()), r
        assert r > 0.01 or balls.float().mean() < seen.float().mean() + 0.2  # not much more
    # behind the walls by more than the truncation and the radius: never observed
    far = torch.tensor([[1.5, 0.0, 0.0], [0.0, -1.5, 0.3], [0.0, 0.0, 1.6]])
    assert not balls_observed(far, 0.05, views, 0.1).any()


def test_observed_hull_holds_every_observed_point():
    """Every point observed_mask keeps lies in the hull and in its extent over any x
    range (the hull only culls what no view observes); the space outside the room's
    walls by more than the margin is outside it."""
    views = _room_views()
    hull = ObservedHull.of(views, 0.1)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.6, 1.6, (40000, 3))
    seen = observed_mask(torch.as_tensor(pts, dtype=torch.float32), views, 0.1).numpy()
    assert seen.mean() > 0.1
    assert hull.holds(pts[seen], 0.0).all()
    # the room is [-1, 1]^3, the margin about 0.25 m: 0.5 m beyond the corners is out
    assert not hull.holds(np.array([[1.5, 1.5, 1.5], [-1.5, 1.5, -1.5]]), 0.05).any()
    assert hull.holds(pts, 0.0).mean() < 0.9  # the corners of the box are cut off
    for x0 in (-1.6, -0.5, 0.7):
        lo, hi = hull.extent(x0, x0 + 0.4)
        p = pts[seen & (pts[:, 0] >= x0) & (pts[:, 0] <= x0 + 0.4)]
        assert (p >= lo - 1e-9).all() and (p <= hi + 1e-9).all()
    assert hull.extent(3.0, 3.5) is None


@pytest.mark.parametrize("cull", [2, 4])
def test_block_culling_gives_the_same_mesh_for_fewer_sdf_queries(cull):
    """Blocks no view observes are never refined (cull_blocks): the mesh of the room is
    the one without block culling, vertex for vertex, for far fewer SDF queries (the
    ball behind the wall and the space outside the room are not evaluated)."""
    views = _room_views()
    calls = {"points": 0}

    def counted(p):
        calls["points"] += p.shape[0]
        return _room(p)

    box = Box(np.array([-1.8, -1.8, -1.2]), np.array([1.8, 1.8, 1.2]))
    ref = extract_mesh(counted, None, box, 0.03, views, 0.1, cull_blocks=0)
    n_ref, calls["points"] = calls["points"], 0
    mesh = extract_mesh(counted, None, box, 0.03, views, 0.1, cull_blocks=cull)
    assert len(ref.faces) > 5000
    # the grid cut to the observed hull starts elsewhere: the same vertices up to float32
    np.testing.assert_allclose(mesh.vertices, ref.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, ref.faces)
    assert calls["points"] < 0.75 * n_ref, (calls["points"], n_ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_coarse_voxels_give_the_mesh_of_every_active_voxel(seed):
    """At 3 cm voxels (a sub-block's half-diagonal 0.52 truncations, more than sub_near)
    the voxels the flood leaves out hold no face: the mesh of every voxel of the active
    blocks evaluated (sub_near=0), for a field of slope 1.2 (a slope rule at sub_near's
    slope lost faces here)."""
    rng = np.random.default_rng(seed)
    centres = torch.as_tensor(rng.uniform(-0.3, 0.3, (3, 3)), dtype=torch.float32)
    k = torch.as_tensor(rng.uniform(8, 12, 3), dtype=torch.float32)

    def sdf_fn(p):  # bumpy balls, in truncation units (0.1 m)
        d = (p[:, None] - centres[None]).norm(dim=-1).min(1).values - 0.22
        return (d + 0.01 * torch.sin(p * k).sum(-1)) / 0.1

    box = Box(np.array([-0.7, -0.7, -0.7]), np.array([0.7, 0.7, 0.7]))
    ref = extract_mesh(sdf_fn, None, box, 0.03, sub_near=0.0)
    mesh = extract_mesh(sdf_fn, None, box, 0.03)
    assert len(ref.faces) > 1000
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_array_equal(mesh.faces, ref.faces)


def _observed_in(points: torch.Tensor, views: ViewSet, trunc: float, k: int) -> torch.Tensor:
    """observed_mask's test in view k alone, with the whole (3, 4) transform at once."""
    w2c = views.w2c[k]
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2].clamp(min=1e-6)
    u = (pc[:, 0] / z * views.K[0, 0] + views.K[0, 2] - views.offset) / views.stride
    v = (pc[:, 1] / z * views.K[1, 1] + views.K[1, 2] - views.offset) / views.stride
    ui, vi = u.round().long(), v.round().long()
    h, w = views.depth.shape[1:]
    inside = (pc[:, 2] > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    d = views.depth[k][vi.clamp(0, h - 1), ui.clamp(0, w - 1)]
    return inside & (d > 0) & (pc[:, 2] <= d + trunc)


@pytest.mark.parametrize("batch", [1, 4, 5])
def test_observed_mask_with_hints_is_any_allowed_view(batch, monkeypatch):
    """With hints, a point passes when some view its group allows passes it: groups
    allowing from no view to all of them (rows of a batch padded with ruled-out views
    that would pass drop them), each view's test as on its own."""
    import mcnd.mesh.extract as ex

    views = _room_views(n=9)
    rng = np.random.default_rng(1)
    pts = torch.as_tensor(rng.uniform(-1.3, 1.3, (6000, 3)), dtype=torch.float32)
    each = torch.stack([_observed_in(pts, views, 0.1, k) for k in range(9)], 1)  # (N, V)
    table = torch.as_tensor(rng.uniform(size=(7, 9)) < np.linspace(0, 1, 7)[:, None])
    table[0], table[-1] = False, True
    group = torch.as_tensor(rng.integers(0, 7, len(pts)))
    ref = (each & table[group]).any(1)
    assert 0.1 < ref.float().mean() < 0.9
    first = ex._first_views
    monkeypatch.setattr(ex, "_first_views", lambda *a: first(*a, batch=batch))
    got = observed_mask(pts, views, 0.1, ex.ViewHints(group, table))
    np.testing.assert_array_equal(got.numpy(), ref.numpy())
    np.testing.assert_array_equal(observed_mask(pts, views, 0.1).numpy(), each.any(1).numpy())


def test_query_chunk_bounds_the_field_calls_and_keeps_the_mesh():
    """query_chunk caps the points of each sdf_fn and color_fn call, and the mesh and its
    colours do not depend on it."""
    views = _room_views()
    sizes = []

    def sdf_fn(p):
        sizes.append(len(p))
        return _room(p)

    def color_fn(p):
        sizes.append(len(p))
        return (p + 2) / 4

    box = Box(np.array([-1.2, -1.2, -1.2]), np.array([1.2, 1.2, 1.2]))
    ref = extract_mesh(_room, lambda p: (p + 2) / 4, box, 0.04, views, 0.1, query_chunk=1 << 20)
    mesh = extract_mesh(sdf_fn, color_fn, box, 0.04, views, 0.1, query_chunk=1000)
    assert len(ref.faces) > 1000 and max(sizes) <= 1000
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_array_equal(mesh.faces, ref.faces)
    np.testing.assert_array_equal(mesh.colors, ref.colors)


def test_pooled_depth_is_the_window_maximum():
    """Each level's map is the largest depth within its half-width of each pixel (the
    window clipped to the image), built level on level."""
    from mcnd.mesh.extract import PooledDepth

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (3, 13, 17)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.3] = 0
    pooled = PooledDepth.of(torch.as_tensor(depth), levels=(1, 2, 3, 8, 20))
    for level, k in enumerate(pooled.levels):
        ref = np.zeros_like(depth)
        for i in range(13):
            for j in range(17):
                win = depth[:, max(0, i - k) : i + k + 1, max(0, j - k) : j + k + 1]
                ref[:, i, j] = win.max((1, 2))
        np.testing.assert_array_equal(pooled.maps[level].numpy(), ref)
    np.testing.assert_array_equal(pooled.whole.numpy(), depth.max((1, 2)))


@pytest.mark.parametrize("layers", [4, 12])
def test_a_surface_crossing_a_slab_plane_between_corners_is_meshed_on_both_sides(layers):
    """A ball of 2.5 cm centred one voxel past a shared slab plane (x index 24) at a
    sub-block face's centre: no sub-block corner changes sign on either side, the next
    slab seeds it at its sub-block's centre, and the slab before it meets it only on the
    plane; it is meshed on both sides, as in the whole grid."""
    x0 = -0.7 + 0.02 * 25  # the ball's centre: voxel (25, 35, 35)

    def sdf_fn(p):
        big = (p - torch.tensor([0.3, 0.1, -0.1])).norm(dim=-1) - 0.25
        small = (p - torch.tensor([x0, 0.0, 0.0])).norm(dim=-1) - 0.025
        return torch.minimum(big, small) / 0.1

    box = Box(np.array([-0.7, -0.7, -0.7]), np.array([0.7, 0.7, 0.7]))
    ref = extract_mesh(sdf_fn, None, box, 0.02)
    mesh = extract_mesh(sdf_fn, None, box, 0.02, max_voxels=71 * 71 * layers)
    cap = (ref.vertices[:, 0] < x0 - 0.01) & (np.abs(ref.vertices[:, 1:]).max(1) < 0.03)
    assert cap.sum() >= 4  # the whole grid meshes the ball's cap before the plane
    assert len(mesh.vertices) == len(ref.vertices) and len(mesh.faces) == len(ref.faces)
    a, b = (torch.as_tensor(m.vertices) for m in (mesh, ref))
    gap = torch.cdist(a, b)  # each vertex's nearest in the other mesh: the same points
    assert float(gap.min(1).values.max()) < 1e-6 and float(gap.min(0).values.max()) < 1e-6


def test_sign_change_at_is_sign_change_corners_at_those_voxels():
    from mcnd.mesh.extract import _sign_change_at

    vol = _sphere_vol(20)
    vol[3, :, 5] = 0.0  # on the level: not above it
    flat = np.flatnonzero(np.random.default_rng(0).uniform(size=vol.shape) < 0.5)
    ref = sign_change_corners(vol).reshape(-1)[flat]
    assert 100 < ref.sum() < len(flat) - 100
    np.testing.assert_array_equal(_sign_change_at(vol, flat), ref)


def test_row_labels_partition_rows_as_unique_rows_do():
    from mcnd.mesh.extract import _row_labels

    rng = np.random.default_rng(0)
    k = rng.integers(-3, 3, (5000, 3)) * np.array([1, 10**6, 10**12])  # wide columns
    ref = np.unique(k, axis=0, return_inverse=True)[1].ravel()
    got = _row_labels(k)
    # the same partition: label i <-> label j one to one
    pairs = np.unique(np.stack([ref, got], 1), axis=0)
    assert len(pairs) == len(np.unique(ref)) == len(np.unique(got))


@pytest.mark.parametrize("layers", [4, 12])
def test_slabs_query_no_point_twice(layers):
    """A slab takes what the slab before it evaluated on their shared plane (PlaneValues)
    instead of querying it again: no point is queried twice, with or without views, and
    the mesh is the one of slabs that query it again."""
    import mcnd.mesh.extract as ex

    views = _room_views()
    box = Box(np.array([-1.2, -1.2, -1.2]), np.array([1.2, 1.2, 1.2]))  # 61^3 at 4 cm
    for v in (None, views):
        seen = []

        def sdf_fn(p, seen=seen):
            seen.append(p.numpy().copy())
            return _room(p)

        mesh = extract_mesh(sdf_fn, None, box, 0.04, v, 0.1, max_voxels=61 * 61 * layers)
        pts = np.concatenate(seen)
        assert len(np.unique(pts, axis=0)) == len(pts)
        lookup = ex.PlaneValues.lookup
        try:  # every shared-plane value queried again instead
            ex.PlaneValues.lookup = lambda self, p, x: np.full(len(p), np.nan, np.float32)
            ref = extract_mesh(_room, None, box, 0.04, v, 0.1, max_voxels=61 * 61 * layers)
        finally:
            ex.PlaneValues.lookup = lookup
        assert len(ref.faces) > 1000
        np.testing.assert_array_equal(mesh.vertices, ref.vertices)
        np.testing.assert_array_equal(mesh.faces, ref.faces)
