"""Mesh extraction: marching cubes on the field's SDF, coloured by the colour decoder,
with unobserved space culled (a voxel must lie inside some keyframe frustum, in
front of or just behind the depth that keyframe observed).

The SDF is evaluated coarse-to-fine: block corners first, then the corners of
the half-size sub-blocks inside the blocks near a surface, then only the voxels
of sub-blocks near a surface, so a room at 2 cm costs a fraction of its full grid.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from mcnd.field.bounds import Box
from mcnd.fileio import write_atomic_with

# points per field query on the CPU: the cpu preset's hash-grid field costs 0.57 s of CPU
# per 400 k points in chunks of 16384 (0.60 at 8192, 0.85 at 65536: its (levels, 8, N)
# index and weight tensors then outgrow the cache)
QUERY_CHUNK_CPU = 16384


@dataclass
class Mesh:
    """vertices (V, 3) float64 world metres, faces (F, 3) int32, colors (V, 3) float64 [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    def write_ply(self, path) -> None:
        """Binary little-endian PLY: float xyz, uchar rgb per vertex, int32 triangles.

        Written here rather than by open3d, which refuses (writes nothing) for a
        mesh with no vertices, a legitimate result of an untrained field. Atomic
        (write_atomic_with): a reader, or a crash, sees the old file or the whole new one.
        """
        v = np.asarray(self.vertices, dtype="<f4").reshape(-1, 3)
        f = np.asarray(self.faces, dtype="<i4").reshape(-1, 3)
        c = np.clip(np.rint(np.asarray(self.colors).reshape(-1, 3) * 255), 0, 255)
        vert = np.empty(len(v), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
        vert["xyz"], vert["rgb"] = v, c.astype(np.uint8)
        face = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", 3)])
        face["n"], face["idx"] = 3, f
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(v)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
        )

        def write(fh) -> None:
            fh.write(header.encode("ascii"))
            fh.write(vert.tobytes())
            fh.write(face.tobytes())

        write_atomic_with(path, write)

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        vs, fs, cs, off = [], [], [], 0
        for m in meshes:
            vs.append(m.vertices), fs.append(m.faces + off), cs.append(m.colors)
            off += len(m.vertices)
        if not vs:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)))
        return Mesh(np.concatenate(vs), np.concatenate(fs).astype(np.int32), np.concatenate(cs))


@dataclass
class ViewSet:
    """Cameras that observed the scene: K (3, 3), w2c (V, 4, 4), depth (V, h, w) at the
    downsampled grid with pixel (i, j) at full-res (offset + j * stride, offset + i * stride)."""

    K: torch.Tensor
    w2c: torch.Tensor
    depth: torch.Tensor
    stride: int
    offset: int


def spread_order(n: int) -> np.ndarray:
    """(n,) a permutation of range(n) that visits it coarse to fine (the van der Corput
    order: 0, n/2, n/4, 3n/4, ...): keyframes far apart in time first, so that an early
    exit over views meets a view that sees a point after a few tries, not after the
    whole stretch of the trajectory that looked elsewhere."""
    bits = max(1, int(np.ceil(np.log2(max(n, 2)))))
    i = np.arange(n)
    rev = np.zeros(n, np.int64)
    for b in range(bits):
        rev |= ((i >> b) & 1) << (bits - 1 - b)
    return np.argsort(rev, kind="stable")


@dataclass
class ViewHints:
    """The views worth trying for each of N points: group (N,) long, the point's group;
    table (G, V) bool, the views that may observe some point of each group (from
    ball_views: the others are known to see none of it)."""

    group: torch.Tensor
    table: torch.Tensor


def _gather(src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """src[idx] for a 1-D src and long idx of any shape, by index_select (several times
    faster than advanced indexing on the CPU)."""
    return src.index_select(0, idx.reshape(-1)).view(idx.shape)


def _first_views(
    n: int, views: ViewSet, test, hints: ViewHints | None, dev, batch: int = 4
) -> torch.Tensor:
    """(n,) bool: some view passes test(idx (1, M) long items, vs (B, M) long views) ->
    (B, M) bool (item idx[0, i] in view vs[j, i]). Each item tries the views its group
    allows (all without hints) in spread_order, `batch` at a time, until one passes: all
    the items that are left take their next batch together (an item with fewer views
    left than `batch` fills its column with views its group rules out, whose results are
    dropped)."""
    V = views.w2c.shape[0]
    order = torch.as_tensor(spread_order(V), device=dev)
    if hints is None:
        group = torch.zeros(n, dtype=torch.long, device=dev)
        allowed = torch.ones(1, V, dtype=torch.bool, device=dev)
    else:
        group, allowed = hints.group, hints.table
    t = allowed[:, order]  # (G, V) in spread order
    count = t.sum(1)  # (G,) the views each group allows
    pos = torch.argsort((~t).to(torch.int8), dim=1, stable=True)  # allowed ones first
    gvt = order[pos].T.contiguous()  # (V, G): the k-th view each group allows, at [k, g]
    seen = torch.zeros(n, dtype=torch.bool, device=dev)
    todo = torch.arange(n, device=dev)  # items not yet passed by any view
    c_todo = _gather(count, group)  # (n,) the views each item may try
    g_todo = group
    top = int(count.max()) if count.numel() else 0
    for k0 in range(0, top, batch):
        left = c_todo > k0
        if not bool(left.all()):
            todo, g_todo, c_todo = todo[left], g_todo[left], c_todo[left]
        if todo.numel() == 0:
            break
        ks = torch.arange(k0, min(k0 + batch, V), device=dev)
        # (B, M): the items along the inner axis, so that every op runs long vector loops
        vs = gvt[k0 : k0 + batch].index_select(1, g_todo)
        ok = test(todo[None, :], vs)
        if k0 + batch > int(c_todo.min()):  # some columns hold views their group rules out
            ok &= ks[:, None] < c_todo[None, :]
        hit = ok.any(0)
        if bool(hit.any()):
            seen[todo[hit]] = True
            miss = ~hit
            todo, g_todo, c_todo = todo[miss], g_todo[miss], c_todo[miss]
    return seen


def _cam_rows(views: ViewSet) -> torch.Tensor:
    """(3, 4, V) float32, contiguous: [j, k] the (V,) entries w2c[:, j, k] of the views
    (row j of the camera transform, column k; 3 the translation)."""
    return views.w2c[:, :3, :].permute(1, 2, 0).contiguous()


def _to_cam(cols: torch.Tensor, rows: torch.Tensor, idx: torch.Tensor, vs: torch.Tensor):
    """cols (3, N) world points (a coordinate a row), rows: _cam_rows; idx, vs: point and
    view indices that broadcast together (e.g. (1, M) points by (B, M) views, or (M, 1)
    by (1, V)) -> x, y, z, each of their broadcast shape: the points in their views'
    cameras."""
    p = [_gather(c, idx) for c in cols]
    out = []
    for j in range(3):
        r = [_gather(rows[j, k], vs) for k in range(4)]
        out.append(r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + r[3])
    return out


def observed_mask(
    points: torch.Tensor, views: ViewSet, truncation: float, hints: ViewHints | None = None
) -> torch.Tensor:
    """(N, 3) world points -> (N,) bool: inside some view's frustum with valid depth there
    and no further than depth + truncation (space behind observed surfaces is unseen).
    hints: only the views they allow are tried for each point (the same result when
    they are conservative, as ball_views' are)."""
    h, w = views.depth.shape[1:]
    depth = views.depth.reshape(-1)
    cols, rows = points.T.contiguous(), _cam_rows(views)
    fx, fy, cx, cy = views.K[0, 0], views.K[1, 1], views.K[0, 2], views.K[1, 2]

    def test(idx, vs):
        x, y, z = _to_cam(cols, rows, idx, vs)
        zs = z.clamp(min=1e-6)
        u = (x / zs * fx + cx - views.offset) / views.stride
        v = (y / zs * fy + cy - views.offset) / views.stride
        ui, vi = u.round().long(), v.round().long()
        inside = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        flat = (vs * h + vi.clamp(0, h - 1)) * w + ui.clamp(0, w - 1)
        d = torch.where(inside, _gather(depth, flat), torch.zeros_like(z))
        return inside & (d > 0) & (z <= d + truncation)

    return _first_views(points.shape[0], views, test, hints, points.device)


@dataclass
class PooledDepth:
    """Max-pooled depth of a ViewSet: maps (L, V, h, w), at level l the largest depth
    within levels[l] pixels of each pixel (a (2 k + 1)^2 window clipped to the image);
    whole (V,), the largest depth of each view."""

    levels: tuple[int, ...]
    maps: torch.Tensor
    whole: torch.Tensor

    @staticmethod
    def of(depth: torch.Tensor, levels: tuple[int, ...] = (1, 2, 4, 8, 16, 32)) -> PooledDepth:
        d = depth.float()
        # each level written into the stacked maps as it is made (a list, then its stack,
        # held both: twice the maps' bytes at the peak)
        maps = torch.empty((len(levels), *d.shape), dtype=d.dtype, device=d.device)
        m, prev = d, 0
        for i, k in enumerate(levels):  # a window of k: one of k - prev around prev's
            if k > prev:
                m = _window_max(_window_max(m, k - prev, 1), k - prev, 2)  # separable
            maps[i] = m
            prev = max(prev, k)
        return PooledDepth(tuple(levels), maps, d.amax((1, 2)))


def _window_max(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """x's largest value within k places along dim (a window of 2 k + 1, clipped to x),
    from a sparse table: the maxima of runs of 2^j, then two overlapping runs."""
    n = x.shape[dim]
    pad = [0, 0] * (x.dim() - 1 - dim) + [k, k]
    xp = torch.nn.functional.pad(x, pad, value=-torch.inf)  # (.., n + 2 k, ..) along dim
    run, j = xp, 1
    while 2 * j <= 2 * k + 1:  # run[i]: the max of xp[i : i + 2 j] once doubled
        m = run.shape[dim] - j
        run = torch.maximum(run.narrow(dim, 0, m), run.narrow(dim, j, m))
        j *= 2
    # window [i, i + 2 k] of xp = runs of j starting at i and at i + 2 k + 1 - j
    return torch.maximum(run.narrow(dim, 0, n), run.narrow(dim, 2 * k + 1 - j, n))


def _ball_test(centres, radius, views, truncation, pooled: PooledDepth):
    """test(idx long balls, vs long views, broadcasting together, e.g. (1, M) balls by
    (B, M) or (M, 1) by (1, V) views) -> bool of their shape for balls_observed and
    ball_views: ball idx[i] may be observed in view vs[i]."""
    dev = centres.device
    L, V = len(pooled.levels), views.w2c.shape[0]
    h, w = views.depth.shape[1:]
    ks = torch.as_tensor(pooled.levels, dtype=torch.float32, device=dev)
    maps = pooled.maps.reshape(-1)
    fx, fy = float(views.K[0, 0]) / views.stride, float(views.K[1, 1]) / views.stride
    cx = (float(views.K[0, 2]) - views.offset) / views.stride
    cy = (float(views.K[1, 2]) - views.offset) / views.stride
    # the frustum's side planes through the borders of the pixels' squares (inward
    # normals, unit length): a ball wholly outside one is outside the image
    sides = torch.tensor(
        [[fx, 0, cx + 0.5], [-fx, 0, w - 0.5 - cx], [0, fy, cy + 0.5], [0, -fy, h - 0.5 - cy]],
        dtype=torch.float32,
        device=dev,
    )
    sides = sides / sides.norm(dim=-1, keepdim=True)
    reach = radius * (1 + 1e-5) + 1e-6

    cols, rows = centres.T.contiguous(), _cam_rows(views)
    sides = sides.tolist()

    def test(idx, vs):
        x, y, z = _to_cam(cols, rows, idx, vs)
        ok = z > -reach
        for (a, b, c), q in zip(sides, (x, x, y, y), strict=True):  # b or a is 0
            ok &= (a * q + c * z if b == 0 else b * q + c * z) >= -reach
        front = z > radius
        zs = torch.where(front, z, torch.ones_like(z))
        gap = (zs - radius).clamp(min=1e-6)
        r_px = torch.maximum(fx * (1 + x.abs() / zs), fy * (1 + y.abs() / zs)) * (radius / gap)
        k = torch.floor(r_px) + 1  # a half-width holding the balls' points' rounded pixels
        lev = torch.searchsorted(ks, k.contiguous())  # L: wider than every window
        lev = torch.where(front, lev, torch.full_like(lev, L))
        wide = lev >= L
        ui, vi = (x / zs * fx + cx).round(), (y / zs * fy + cy).round()
        kk = torch.where(wide, torch.inf, _gather(ks, lev.clamp(max=L - 1)))
        ok &= (ui + kk >= 0) & (ui - kk <= w - 1) & (vi + kk >= 0) & (vi - kk <= h - 1)
        uc, vc = ui.clamp(0, w - 1).long(), vi.clamp(0, h - 1).long()
        flat = ((lev.clamp(max=L - 1) * V + vs) * h + vc) * w + uc
        d = torch.where(wide, _gather(pooled.whole, vs), _gather(maps, flat))
        return ok & (d > 0) & (z - radius <= d + truncation)

    return test


def balls_observed(
    centres: torch.Tensor,
    radius: float,
    views: ViewSet,
    truncation: float,
    pooled: PooledDepth | None = None,
    hints: ViewHints | None = None,
) -> torch.Tensor:
    """(N, 3) world centres of balls of `radius` m -> (N,) bool, conservative: False only
    where no point of the ball can pass observed_mask (in no view does it project into
    the image with valid depth and lie no further than that depth + truncation).

    Per view, the ball's projection lies within R grid pixels of its centre's
    (R = f r (1 + |x / z|) / (z - r) / stride on each image axis, z the centre's depth),
    so its points' rounded pixels within floor(R) + 1 of the centre's rounded pixel;
    the ball passes when its nearest depth z - r is at most the largest depth of such a
    window around the centre's pixel (clamped into the image; PooledDepth) + truncation.
    A ball reaching the camera plane (z <= r), or wider than the largest window, is
    compared with the view's largest depth; a ball wholly outside one of the frustum's
    side planes (or behind the camera) is not in the view. pooled:
    PooledDepth.of(views.depth), when the caller has it already; hints: as observed_mask's.
    """
    if pooled is None:
        pooled = PooledDepth.of(views.depth)
    test = _ball_test(centres, radius, views, truncation, pooled)
    return _first_views(centres.shape[0], views, test, hints, centres.device)


def ball_views(
    centres: torch.Tensor,
    radius: float,
    views: ViewSet,
    truncation: float,
    pooled: PooledDepth | None = None,
) -> torch.Tensor:
    """(N, 3) ball centres -> (N, V) bool: balls_observed's test in every view (no early
    exit): the table of ViewHints for the points inside the balls."""
    if pooled is None:
        pooled = PooledDepth.of(views.depth)
    test = _ball_test(centres, radius, views, truncation, pooled)
    N, V = centres.shape[0], views.w2c.shape[0]
    dev = centres.device
    out = torch.zeros(N, V, dtype=torch.bool, device=dev)
    step = max(1, (1 << 20) // max(V, 1))  # about a million ball-view pairs at a time
    vs = torch.arange(V, device=dev)[None, :]
    for i in range(0, N, step):
        out[i : i + step] = test(torch.arange(i, min(i + step, N), device=dev)[:, None], vs)
    return out


@dataclass
class ObservedHull:
    """A convex polytope holding every point observed_mask can pass: the points p with
    lo (K,) <= normals (K, 3) @ p <= hi (K,) (world metres, unit normals)."""

    normals: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @staticmethod
    def of(views: ViewSet, truncation: float) -> ObservedHull:
        """The slabs, along 13 directions (the axes of the observed points' spread, their
        face and body diagonals), holding the cameras and every valid depth pixel's
        point, widened by the margin observed_mask allows: a passing point lies on a ray
        through its pixel's square (half a grid pixel around the centre) from the camera
        no further than depth + truncation, so within truncation |ray| of the segment
        from the camera to the pixel's point, plus (depth + truncation) times the
        square's half-width (normalised). The convex hull of the cameras and points
        holds those segments."""
        depth = torch.as_tensor(views.depth).detach().cpu().double().numpy()  # (V, h, w)
        V, h, w = depth.shape
        K = torch.as_tensor(views.K).detach().cpu().double().numpy()
        w2c = torch.as_tensor(views.w2c).detach().cpu().double().numpy()
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        u = views.offset + np.arange(w) * views.stride
        v = views.offset + np.arange(h) * views.stride
        rx, ry = (u - cx) / fx, (v - cy) / fy
        rays = np.stack(np.broadcast_arrays(rx[None, :], ry[:, None], 1.0), -1).reshape(-1, 3)
        R, t = w2c[:, :3, :3], w2c[:, :3, 3]
        cams = -np.einsum("vji,vj->vi", R, t)  # (V, 3) camera centres
        d = depth.reshape(V, -1)  # (V, P)
        ok = d > 0
        # the axes of the spread of a sample of the points (any axes would do)
        flat = np.flatnonzero(ok)  # np.nonzero(ok)'s pairs, as one index (half the bytes)
        vi, pi = np.divmod(flat[:: max(1, len(flat) // 20000)], d.shape[1])
        del flat
        pc = rays[pi] * d[vi, pi, None]
        c = np.concatenate([np.einsum("pji,pj->pi", R[vi], pc - t[vi]), cams])
        _, _, axes = np.linalg.svd(c - c.mean(0), full_matrices=False)  # (3, 3) rows
        e = [axes[0], axes[1], axes[2]]
        dirs = list(e)
        for a in range(3):
            for b in range(a + 1, 3):
                dirs += [(e[a] + e[b]) / np.sqrt(2), (e[a] - e[b]) / np.sqrt(2)]
        for s1 in (1, -1):
            for s2 in (1, -1):
                dirs.append((e[0] + s1 * e[1] + s2 * e[2]) / np.sqrt(3))
        n = np.stack(dirs)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        # the pixels' points in the world along each normal, in float32 (a margin of 1e-4 m
        # covers its rounding): n . R^T (d ray - t) = d ray . (R n) - t . (R n)
        cp = cams @ n.T
        lo_p, hi_p = cp.min(0), cp.max(0)
        Rn = R @ n.T  # (V, 3, K): the normals in each camera
        nR = torch.as_tensor(Rn.transpose(0, 2, 1), dtype=torch.float32)  # (V, K, 3)
        c = torch.as_tensor(np.einsum("vj,vjk->vk", t, Rn), dtype=torch.float32)
        rays_t = torch.as_tensor(rays.T, dtype=torch.float32)  # (3, P)
        dt, okt = torch.as_tensor(d, dtype=torch.float32), torch.as_tensor(ok)
        for i in range(0, V, 16):  # (16, 13, P) float32: 4 MB at P = 4800 pixels
            a = (nR[i : i + 16].reshape(-1, 3) @ rays_t).view(-1, len(n), rays_t.shape[1])
            proj = a * dt[i : i + 16, None, :] - c[i : i + 16, :, None]
            valid = okt[i : i + 16, None, :]  # proj: (B, K, P)
            lo_b = torch.where(valid, proj, torch.inf).amin((0, 2)).double().numpy()
            hi_b = torch.where(valid, proj, -torch.inf).amax((0, 2)).double().numpy()
            lo_p, hi_p = np.minimum(lo_p, lo_b), np.maximum(hi_p, hi_b)
        half = 0.5 * views.stride
        ray = np.sqrt(
            1 + ((np.abs(rx).max() + half / fx) ** 2) + ((np.abs(ry).max() + half / fy) ** 2)
        )
        width = half * np.hypot(1 / fx, 1 / fy)
        if not ok.any():  # nothing observed: no point passes
            return ObservedHull(n, np.full(len(n), np.inf), np.full(len(n), -np.inf))
        margin = truncation * ray + (float(d.max()) + truncation) * width
        margin = margin * (1 + 1e-4) + 1e-4
        return ObservedHull(n, lo_p - margin, hi_p + margin)

    def holds(self, centres: np.ndarray, radius: float) -> np.ndarray:
        """(N, 3) centres of balls of `radius` m -> (N,) bool: the ball meets the hull's
        slabs (False: none of its points can be observed)."""
        p = np.asarray(centres, np.float64) @ self.normals.T
        return ((p >= self.lo - radius) & (p <= self.hi + radius)).all(1)

    def extent(self, x0: float, x1: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The box (lo (3,), hi (3,)) of the hull's points with x0 <= x <= x1 (None: none),
        from the vertices of that polytope: where three of its planes meet and no other
        plane is crossed (its extremes lie on them): the hull's vertices in the range,
        and where two of its planes meet the planes x = x0 and x = x1."""
        if not (np.isfinite(self.lo).all() and np.isfinite(self.hi).all()):
            return None
        A = np.concatenate([self.normals, -self.normals])  # A p <= b
        b = np.concatenate([self.hi, -self.lo])
        i, j = np.triu_indices(len(A), 1)
        ex = np.broadcast_to(np.array([1.0, 0.0, 0.0]), (len(i), 3))
        pts = [_hull_vertices(A, b)]
        for x in (x0, x1):
            M = np.stack([A[i], A[j], ex], 1)
            pts.append(_solve3(M, np.stack([b[i], b[j], np.full(len(i), x)], 1)))
        p = np.concatenate(pts)
        tol = 1e-7 * (1 + np.abs(b))
        p = p[(p @ A.T <= b + tol).all(1) & (p[:, 0] >= x0 - 1e-9) & (p[:, 0] <= x1 + 1e-9)]
        if not len(p):
            return None
        lo, hi = p.min(0), p.max(0)
        lo[0], hi[0] = x0, x1
        return lo, hi


def _solve3(M: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """(T, 3, 3) systems, (T, 3) right-hand sides -> (T', 3): the solutions of the
    non-singular ones."""
    ok = np.abs(np.linalg.det(M)) > 1e-9
    return np.linalg.solve(M[ok], rhs[ok][..., None])[..., 0]


def _hull_vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 3): the points where three planes of A p <= b meet (not all vertices: the
    caller keeps those inside)."""
    i, j, k = np.array(list(itertools.combinations(range(len(A)), 3))).T
    return _solve3(np.stack([A[i], A[j], A[k]], 1), np.stack([b[i], b[j], b[k]], 1))


def sign_change_corners(vol: np.ndarray, level: float = 0.0) -> np.ndarray:
    """(X, Y, Z) volume -> (X, Y, Z) bool: True at the last corner (highest index) of every
    cube whose 8 corners are not all on one side of `level` (the cubes marching cubes
    makes faces in; skimage reads its mask there); False on the first slice of each axis."""
    above = vol > level
    any_a = np.zeros(tuple(n - 1 for n in vol.shape), bool)
    all_a = np.ones_like(any_a)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c = above[
                    dx : dx + any_a.shape[0], dy : dy + any_a.shape[1], dz : dz + any_a.shape[2]
                ]
                any_a |= c
                all_a &= c
    out = np.zeros(vol.shape, bool)
    out[1:, 1:, 1:] = any_a & ~all_a
    return out


def _sign_change_at(vol: np.ndarray, flat: np.ndarray, level: float = 0.0) -> np.ndarray:
    """sign_change_corners(vol, level).reshape(-1)[flat] for (N,) flat indices, from their
    cubes' 8 corners only."""
    _, Y, Z = vol.shape
    i = np.unravel_index(flat, vol.shape)
    inner = (i[0] > 0) & (i[1] > 0) & (i[2] > 0)
    f = flat[inner]
    v = vol.reshape(-1)
    any_a = np.zeros(len(f), bool)
    all_a = np.ones(len(f), bool)
    for o in (0, 1, Z, Z + 1, Y * Z, Y * Z + 1, Y * Z + Z, Y * Z + Z + 1):
        c = v[f - o] > level
        any_a |= c
        all_a &= c
    out = np.zeros(len(flat), bool)
    out[inner] = any_a & ~all_a
    return out


def block_voxels(active: np.ndarray, idx: list[np.ndarray], dims: list[int]) -> np.ndarray:
    """(Bx, By, Bz) bool blocks, block b of axis d spanning voxels idx[d][b]..idx[d][b + 1]
    (idx[d]: increasing corner indices from 0 to dims[d] - 1) -> dims bool: the voxels of
    the active blocks, their faces included."""
    out = active
    for d, (c, n) in enumerate(zip(idx, dims, strict=True)):
        i = np.arange(n)
        b = (np.searchsorted(c, i, side="right") - 1).clip(0, len(c) - 2)
        # voxel i lies in block b; on a corner between two blocks, also in block b - 1
        b2 = np.where((i == c[b]) & (b > 0), b - 1, b)
        out = np.take(out, b, axis=d) | np.take(out, b2, axis=d)  # separable: axis by axis
    return out


def _take3(a: np.ndarray, idx: list[np.ndarray]) -> np.ndarray:
    """a[np.ix_(*idx)], one axis at a time (the small axes first: cheaper)."""
    for d, i in enumerate(idx):
        a = np.take(a, i, axis=d)
    return a


def _full_size(idx: list[np.ndarray], size: int) -> np.ndarray:
    """(len(idx[0]) - 1, ...) bool: the blocks between consecutive corner indices idx[d]
    that span `size` voxels along every axis."""
    out = np.ones(tuple(len(c) - 1 for c in idx), bool)
    for d, c in enumerate(idx):
        out &= (np.diff(c) == size).reshape([-1 if e == d else 1 for e in range(3)])
    return out


def _closed_voxels(sb: np.ndarray, sidx: list[np.ndarray], dims: list[int]) -> np.ndarray:
    """(K, 3) sub-block indices -> (K, P) flat voxel indices of each closed sub-block
    (its faces included; a sub-block narrower than the largest repeats its last plane)."""
    span = max(int(np.diff(c).max()) for c in sidx)
    o = np.arange(span + 1)
    ax = [np.minimum(c[sb[:, d], None] + o, c[sb[:, d] + 1, None]) for d, c in enumerate(sidx)]
    flat = (ax[0][:, :, None, None] * dims[1] + ax[1][:, None, :, None]) * dims[2]
    return (flat + ax[2][:, None, None, :]).reshape(len(sb), -1)


def _seed_from_plane(vol, s_act, seeds, ss, sidx, known, evaluate, axes, layer: int) -> None:
    """Seed (in place) the active sub-blocks of x layer `layer` (the first or the last)
    whose voxels on the slab's outer x plane differ in sign from their corners (which
    share one sign where they are no seed); those voxels are evaluated into vol and
    known."""
    dims = list(vol.shape)
    yz = np.argwhere(s_act[layer] & ~seeds[layer])
    if not len(yz):
        return
    sb = np.concatenate([np.full((len(yz), 1), layer), yz], 1)
    cube = _closed_voxels(sb, sidx, dims)  # (K, P) flat voxel indices, x offset major
    face = cube.reshape(len(sb), max(int(np.diff(c).max()) for c in sidx) + 1, -1)
    face = face[:, 0 if layer == 0 else -1]  # (K, Q) the voxels on plane x
    flat_vol, flat_known = vol.reshape(-1), known.reshape(-1)
    todo = np.unique(face[~flat_known[face]])
    if len(todo):
        sel = np.stack(np.unravel_index(todo, dims), -1)
        flat_vol[todo] = evaluate(np.stack([axes[d][sel[:, d]] for d in range(3)], -1))
        flat_known[todo] = True
    corner = ss[tuple(sb.T)] > 0  # the low corner's sign: all corners share it
    diff = ((flat_vol[face] > 0) != corner[:, None]).any(1)
    seeds[tuple(sb[diff].T)] = True


def _flood_sub_blocks(
    vol: np.ndarray,
    s_act: np.ndarray,
    seeds: np.ndarray,
    sidx: list[np.ndarray],
    known: np.ndarray,
    evaluate: Callable[[np.ndarray], np.ndarray],
    axes: list[np.ndarray],
) -> np.ndarray:
    """Evaluate, in place in vol (X, Y, Z), the voxels of the active sub-blocks (s_act,
    (Sx, Sy, Sz) bool) that a surface reaches; vol holds in s_act each voxel's nearest
    sub-block corner's value (the sign all corners of a sub-block share, where they
    do); known (X, Y, Z) bool: voxels whose vol is evaluated already (updated). Returns
    the (X, Y, Z) bool mask of the evaluated sub-blocks' voxels (faces included).

    First the seeds (the sub-blocks whose corners change sign); then, until none is
    left, every other active sub-block next to one just evaluated some voxel of which
    (on its boundary, evaluated by that neighbour) differs in sign from its corners: a
    surface that leaves an evaluated sub-block through a face or an edge changes the
    sign of a voxel there. So the faces are those of a full evaluation of s_act, less
    the surfaces wholly inside active sub-blocks whose corners and boundary voxels
    share one sign (a surface smaller than a sub-block, or thinner than one between
    its corner planes)."""
    dims = list(vol.shape)
    sshape = s_act.shape
    flat_vol, flat_known = vol.reshape(-1), known.reshape(-1)
    mask = np.zeros(vol.size, bool)
    done = np.zeros(s_act.size, bool)
    new = np.argwhere(seeds & s_act)
    off = np.indices((3, 3, 3)).reshape(3, -1).T - 1  # (27, 3) neighbour offsets
    slot = np.empty(max(vol.size, s_act.size), np.int64)  # for _distinct

    def _distinct(ids: np.ndarray) -> np.ndarray:  # ids without repeats (unsorted)
        slot[ids] = np.arange(len(ids))
        return ids[slot[ids] == np.arange(len(ids))]

    while len(new):
        done[np.ravel_multi_index(tuple(new.T), sshape)] = True
        vox = _closed_voxels(new, sidx, dims).reshape(-1)
        vox = _distinct(vox[~mask[vox]])
        mask[vox] = True
        todo = vox[~flat_known[vox]]
        if len(todo):
            sel = np.stack(np.unravel_index(todo, dims), -1)
            flat_vol[todo] = evaluate(np.stack([axes[d][sel[:, d]] for d in range(3)], -1))
            flat_known[todo] = True
        # the active sub-blocks next to the new ones whose closed voxels change sign now
        nb = (new[:, None, :] + off[None]).reshape(-1, 3)
        nb = nb[((nb >= 0) & (nb < np.array(sshape))).all(1)]
        f = np.ravel_multi_index(tuple(nb.T), sshape)
        f = _distinct(f[s_act.reshape(-1)[f] & ~done[f]])
        if not len(f):
            break
        cand = np.stack(np.unravel_index(f, sshape), -1)
        v = flat_vol[_closed_voxels(cand, sidx, dims)]
        new = cand[(v > 0).any(1) & (v <= 0).any(1)]
    return mask.reshape(dims)


def _grid_axes(box: Box, voxel: float) -> list[np.ndarray]:
    return [np.arange(lo, hi + 1e-9, voxel) for lo, hi in zip(box.lo, box.hi, strict=True)]


@torch.no_grad()
@threadpool_limits.wrap(limits=1, user_api="blas")  # skinny products: more threads only spin
def extract_mesh(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    color_fn: Callable[[torch.Tensor], torch.Tensor] | None,
    box: Box,
    voxel: float,
    views: ViewSet | None = None,
    truncation: float = 0.1,
    keep: Callable[[torch.Tensor], torch.Tensor] | None = None,
    block: int = 4,
    chunk: int = 65536,
    device: torch.device | str = "cpu",
    sub_near: float = 0.45,
    max_voxels: int = 4_000_000,
    cull_blocks: int = 4,
    query_chunk: int | None = None,
) -> Mesh:
    """Marching cubes of sdf_fn's zero level inside `box` at `voxel` metres.

    sdf_fn: (M, 3) world -> (M,) sdf (any positive scale, 0 at surfaces);
    color_fn: (M, 3) world -> (M, 3) rgb or None; views: cull unobserved
    voxels; keep: (M, 3) -> (M,) bool extra mask (inside some submap box).
    block: voxels a coarse block spans (a block is active when a corner has
    |sdf| < 0.95 or its corners' signs differ); an even block is split into
    sub-blocks of block // 2, active when a corner has |sdf| < sub_near or their
    signs differ (sdf in truncation units); the voxels of the active sub-blocks are
    evaluated where a surface reaches them (_flood_sub_blocks: from the sub-blocks
    whose corners, or centre voxel, change sign, across the boundary voxels that do)
    (sub_near 0: no sub-blocks, every voxel of an active block evaluated).
    max_voxels: a larger grid is cut along x into slabs of at most about this
    many voxels, whole blocks thick, sharing their boundary planes; each is
    meshed on its own (memory is bounded by a slab, not the room) and the
    vertices on the shared planes are welded: one surface (each slab seeds its flood
    also from the sign changes on its shared planes, where a surface arrives from the
    other slab: the whole grid's mesh).
    cull_blocks (with views): blocks no view can observe (balls_observed) are never
    refined: first groups of cull_blocks^3 blocks are tested, the SDF is evaluated at
    the block corners of the groups that pass (and one block around them), then the
    active blocks (and their neighbours) are tested one by one; a block stays active
    when it or a neighbour passed, so every cube whose faces the view culling keeps
    has all its corners as without this pass: the same mesh. 0: no block culling.
    query_chunk: points per sdf_fn / color_fn call (None: QUERY_CHUNK_CPU on the CPU,
    where a field's per-point intermediates then stay in cache, else chunk); the
    view culling takes chunk * 4 voxels at a time.
    """
    if query_chunk is None:
        query_chunk = QUERY_CHUNK_CPU if torch.device(device).type == "cpu" else chunk
    axes = _grid_axes(box, voxel)
    dims = [len(a) for a in axes]
    if min(dims) < 2:
        return Mesh.concat([])
    step = max(block, (max_voxels // (dims[1] * dims[2])) // block * block)
    pooled = hull = None
    if views is not None and cull_blocks > 0:
        pooled = PooledDepth.of(torch.as_tensor(views.depth, device=device))
        hull = ObservedHull.of(views, truncation)
    parts, planes = [], []
    shared: dict = {"out": None}  # the SDF a slab knows on its last plane, for the next
    for s in range(0, dims[0] - 1, step):
        e = min(s + step, dims[0] - 1)
        slab = [axes[0][s : e + 1], axes[1], axes[2]]
        if hull is not None:
            slab = _crop_to_hull(slab, hull, voxel, block * cull_blocks)
        shared["in"], shared["out"] = shared["out"], None
        if slab is None:
            parts.append(Mesh.concat([]))
        else:
            parts.append(
                _extract_grid(
                    sdf_fn,
                    color_fn,
                    slab,
                    voxel,
                    views,
                    truncation,
                    keep,
                    block,
                    chunk,
                    device,
                    sub_near,
                    cull_blocks,
                    pooled,
                    hull,
                    query_chunk,
                    (s > 0, e < dims[0] - 1),
                    shared,
                )  # fmt: skip
            )
        if e < dims[0] - 1:
            planes.append(axes[0][e])
    return _weld(Mesh.concat(parts), planes, voxel) if len(parts) > 1 else parts[0]


@dataclass
class PlaneValues:
    """The SDF a slab evaluated on its last x plane: ys (Y,), zs (Z,) its voxel axes,
    values (Y, Z) float32, NaN where not evaluated; the next slab's first plane is that
    plane (the same floats on a sub-range of the same axes), so it looks them up."""

    ys: np.ndarray
    zs: np.ndarray
    values: np.ndarray

    def lookup(self, pts: np.ndarray, x: float) -> np.ndarray:
        """(N, 3) points -> (N,) float32: their values where they lie on plane x at a
        voxel of the axes, NaN elsewhere."""
        out = np.full(len(pts), np.nan, np.float32)
        on = np.flatnonzero(pts[:, 0] == x)
        if not len(on):
            return out
        iy = np.searchsorted(self.ys, pts[on, 1]).clip(0, len(self.ys) - 1)
        iz = np.searchsorted(self.zs, pts[on, 2]).clip(0, len(self.zs) - 1)
        hit = (self.ys[iy] == pts[on, 1]) & (self.zs[iz] == pts[on, 2])
        out[on[hit]] = self.values[iy[hit], iz[hit]]
        return out


def _crop_to_hull(
    slab: list[np.ndarray], hull: ObservedHull, voxel: float, lattice: int
) -> list[np.ndarray] | None:
    """A slab's voxel axes cut, along y and z, to the box of the hull's points in its x
    range (two voxels wider, for the corners of the cubes that hold observed voxels),
    starting at multiples of `lattice` voxels and ending on one or at the axis' end, so
    the blocks and groups are those of the whole slab. None: the hull misses the slab."""
    box = hull.extent(float(slab[0][0]), float(slab[0][-1]))
    if box is None:
        return None
    out = [slab[0]]
    for d in (1, 2):
        a = slab[d]
        i0 = int(np.floor((box[0][d] - 2 * voxel - a[0]) / voxel))
        i1 = int(np.ceil((box[1][d] + 2 * voxel - a[0]) / voxel))
        i0 = max(0, i0 // lattice * lattice)
        i1 = min(len(a) - 1, -(-i1 // lattice) * lattice)
        if i1 - i0 < 1:
            return None
        out.append(a[i0 : i1 + 1])
    return out


def _weld(mesh: Mesh, planes: list[float], voxel: float) -> Mesh:
    """Merge the vertices that two slabs both made on their shared planes x = planes[i]
    (the same grid edges, so the same points up to rounding); faces reindexed."""
    v = mesh.vertices
    if not len(v) or not planes:
        return mesh
    tol = 1e-4 * voxel
    on = np.zeros(len(v), bool)
    for x in planes:
        on |= np.abs(v[:, 0] - x) < tol
    idx = np.arange(len(v))
    sel = np.flatnonzero(on)
    if len(sel) > 1:
        # copies differ by float rounding (far under tol), so they share their cell in one
        # of the tol grids shifted by 0 or tol / 2 along each axis (one shift splits no
        # coordinate of theirs): merge along all 8 (the least index of each connected set)
        shifts = np.stack(np.meshgrid(*[[0.0, 0.5]] * 3, indexing="ij"), -1).reshape(-1, 3)
        q = v[sel] / tol
        keys = [_row_labels(np.floor(q + s).astype(np.int64)) for s in shifts]
        label = np.arange(len(sel))
        while True:
            new = label.copy()
            for k in keys:
                low = np.full(k.max() + 1, len(sel))
                np.minimum.at(low, k, new)
                new = low[k]
            if np.array_equal(new, label):
                break
            label = new
        idx[sel] = sel[label]
    used, new_idx = np.unique(idx, return_inverse=True)
    faces = new_idx.reshape(-1)[mesh.faces].astype(np.int32)
    return Mesh(v[used], faces, mesh.colors[used])


def _row_labels(k: np.ndarray) -> np.ndarray:
    """(N, 3) int64 rows -> (N,) int64, equal where the rows are (np.unique(k, axis=0)'s
    inverse up to numbering): one 1-D unique of the rows packed into one integer, each
    column first ranked by its own unique values (the planes' few x cells)."""
    ranks = [np.unique(c, return_inverse=True) for c in k.T]
    size = [len(u) for u, _ in ranks]
    if float(size[0]) * size[1] * size[2] >= 2.0**62:
        return np.unique(k, axis=0, return_inverse=True)[1].ravel()
    packed = (ranks[0][1].ravel() * size[1] + ranks[1][1].ravel()) * size[2] + ranks[2][1].ravel()
    return np.unique(packed, return_inverse=True)[1].ravel()


def dilate(m: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (X, Y, Z) bool: True where m or any of the 26 neighbours is."""
    p = np.pad(m, 1)
    out = np.zeros_like(m)
    X, Y, Z = m.shape
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out |= p[dx : dx + X, dy : dy + Y, dz : dz + Z]
    return out


def reach_low(m: np.ndarray, low: bool = True) -> np.ndarray:
    """(X, Y, Z) bool blocks -> (X, Y, Z) bool: True at b where m is True at b + o for some
    o in {0, 1}^3 (low=False: at b - o). Marching cubes reads its mask at a cube's last
    corner, so a cube whose last corner lies in block b has its corners in the blocks
    b - o: the blocks reach_low(observed) hold every corner of the cubes kept."""
    out = m.copy()
    X, Y, Z = m.shape
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                if low:
                    out[: X - dx, : Y - dy, : Z - dz] |= m[dx:, dy:, dz:]
                else:
                    out[dx:, dy:, dz:] |= m[: X - dx, : Y - dy, : Z - dz]
    return out


def block_corners(m: np.ndarray) -> np.ndarray:
    """(Bx, By, Bz) bool blocks -> (Bx + 1, By + 1, Bz + 1) bool: the corners of the True ones."""
    out = np.zeros(tuple(n + 1 for n in m.shape), bool)
    X, Y, Z = m.shape
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                out[dx : dx + X, dy : dy + Y, dz : dz + Z] |= m
    return out


def _block_balls(axes, idx, which=None):
    """Blocks between consecutive corner indices idx[d] of the voxel axes (those where
    `which`, a (Bx, By, Bz) bool mask, is True; all when None) -> centres (M, 3) float32
    tensor, radius (of the ball around the largest block), sel (M, 3) block indices."""
    lo = [a[c[:-1]] for a, c in zip(axes, idx, strict=True)]
    hi = [a[c[1:]] for a, c in zip(axes, idx, strict=True)]
    half = [float((h - lo_).max()) / 2 if len(h) else 0.0 for lo_, h in zip(lo, hi, strict=True)]
    radius = float(np.linalg.norm(half)) * (1 + 1e-6) + 1e-9
    shape = tuple(len(c) - 1 for c in idx)
    sel = np.argwhere(which) if which is not None else np.indices(shape).reshape(3, -1).T
    centres = np.stack([(lo[d][sel[:, d]] + hi[d][sel[:, d]]) / 2 for d in range(3)], -1)
    return torch.as_tensor(centres, dtype=torch.float32), radius, sel


def _extract_grid(
    sdf_fn,
    color_fn,
    axes,
    voxel,
    views,
    truncation,
    keep,
    block,
    chunk,
    device,
    sub_near,
    cull_blocks=0,
    pooled=None,
    hull=None,
    query_chunk=None,
    cut=(False, False),
    shared=None,
) -> Mesh:
    """extract_mesh on one grid: axes, the (X,), (Y,), (Z,) world coordinates of its voxels;
    cut: whether its first and its last x plane are shared with another slab."""
    from skimage.measure import marching_cubes

    dims = [len(a) for a in axes]
    query_chunk = query_chunk or chunk
    given = shared.get("in") if shared is not None else None  # PlaneValues on axes[0][0]

    def query(pts: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(pts), query_chunk):
            p = torch.as_tensor(pts[i : i + query_chunk], dtype=torch.float32, device=device)
            out.append(sdf_fn(p).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    def evaluate(pts: np.ndarray) -> np.ndarray:
        if given is None or not len(pts):
            return query(pts)
        val = given.lookup(pts, float(axes[0][0]))  # NaN: not known on the shared plane
        todo = np.isnan(val)
        val[todo] = query(pts[todo])
        return val

    # coarse pass on block corners
    cidx = [np.unique(np.r_[np.arange(0, n, block), n - 1]) for n in dims]
    cg = np.stack(np.meshgrid(*[a[i] for a, i in zip(axes, cidx, strict=True)], indexing="ij"), -1)
    possible = None  # blocks some view may observe (None: all)
    if views is not None and cull_blocks > 0:
        pooled = pooled or PooledDepth.of(torch.as_tensor(views.depth, device=device))
        # groups of cull_blocks^3 blocks: the views that may observe each (ViewHints)
        gidx = [np.unique(np.r_[c[::cull_blocks], c[-1]]) for c in cidx]
        gshape = tuple(len(g) - 1 for g in gidx)
        gc, gr, _ = _block_balls(axes, gidx)
        table = torch.zeros(len(gc), views.w2c.shape[0], dtype=torch.bool, device=device)
        g_in = np.ones(len(gc), bool) if hull is None else hull.holds(gc.numpy(), gr)
        if g_in.any():  # (G, V): only the groups that meet the hull
            gi = torch.as_tensor(np.flatnonzero(g_in), device=device)
            table[gi] = ball_views(gc[g_in].to(device), gr, views, truncation, pooled)
        # the group of each block, and of each voxel, along each axis
        b_grp = [
            np.searchsorted(g, c[:-1], side="right") - 1 for g, c in zip(gidx, cidx, strict=True)
        ]
        v_grp = [
            (np.searchsorted(g, np.arange(n), side="right") - 1).clip(0, len(g) - 2)
            for g, n in zip(gidx, dims, strict=True)
        ]
        possible = table.any(1).cpu().numpy().reshape(gshape)[np.ix_(*b_grp)]
        if hull is not None and possible.any():  # and the blocks that meet the hull
            pc_, pr_, psel = _block_balls(axes, cidx, possible)
            possible[tuple(psel.T)] = hull.holds(pc_.numpy(), pr_)
        need = block_corners(reach_low(possible))
        cs = np.full(cg.shape[:3], np.nan, np.float32)
        cs[need] = evaluate(cg[need])
    else:
        cs = evaluate(cg.reshape(-1, 3)).reshape(cg.shape[:3])
    near = np.abs(cs) < 0.95
    pos, neg = cs > 0, cs <= 0

    # a block (between consecutive coarse corners) is active if any corner is near or signs differ
    def corners_any(m):
        return (
            m[:-1, :-1, :-1]
            | m[1:, :-1, :-1]
            | m[:-1, 1:, :-1]
            | m[:-1, :-1, 1:]
            | m[1:, 1:, :-1]
            | m[1:, :-1, 1:]
            | m[:-1, 1:, 1:]
            | m[1:, 1:, 1:]
        )

    active = corners_any(near) | (corners_any(pos) & corners_any(neg))
    if possible is not None:
        # a cube kept by the view culling has its last corner in an observed block b and
        # its corners in the blocks b - o (reach_low), which keep their state
        tested = reach_low(active, low=False) & possible
        bc, br, bsel = _block_balls(axes, cidx, tested)
        grp = np.ravel_multi_index(tuple(b_grp[d][bsel[:, d]] for d in range(3)), gshape)
        hints = ViewHints(torch.as_tensor(grp, device=device), table)
        seen = np.zeros(active.shape, bool)
        seen[tuple(bsel.T)] = (
            balls_observed(bc.to(device), br, views, truncation, pooled, hints).cpu().numpy()
        )
        active &= reach_low(seen)
        # the blocks that may hold an observed point: no voxel of the others (of their
        # closed cube, which their ball holds) needs the view culling
        observable = seen | (possible & ~tested)
    # a block's half-diagonal must stay under the truncation so that any surface in it
    # leaves some corner with |sdf| < 1; no dilation is needed then
    dil = active
    # unevaluated voxels take their nearest block corner's value (keeps signs consistent)
    near_c = [
        np.searchsorted(c, np.arange(n) - block / 2).clip(0, len(c) - 1)
        for c, n in zip(cidx, dims, strict=True)
    ]
    vol = _take3(np.nan_to_num(cs, nan=1.0), near_c)  # not evaluated: free (float32)
    mask = block_voxels(dil, cidx, dims)
    half = block // 2
    if sub_near > 0 and half >= 1 and block % 2 == 0 and mask.any():
        # sub-blocks: their corners (a refinement of the block corners) in the active blocks,
        # then the voxels of the sub-blocks near a surface only
        sidx = [np.unique(np.r_[np.arange(0, n, half), n - 1]) for n in dims]
        need = mask[np.ix_(*sidx)]
        ss = np.full(need.shape, np.nan, np.float32)
        pos_c = [np.searchsorted(si, ci) for si, ci in zip(sidx, cidx, strict=True)]
        ss[np.ix_(*pos_c)] = cs  # the block corners are sub-block corners: known
        todo = need & np.isnan(ss)
        st = np.argwhere(todo)
        ss[todo] = evaluate(np.stack([axes[d][sidx[d][st[:, d]]] for d in range(3)], -1))
        s_act = corners_any(np.abs(ss) < sub_near) | (corners_any(ss > 0) & corners_any(ss <= 0))
        # only in active blocks (a sub-block of a culled block has one evaluated corner, a
        # block corner, and near the surface it would pass on that corner alone)
        parent = [
            np.searchsorted(c, si[:-1], side="right") - 1 for c, si in zip(cidx, sidx, strict=True)
        ]
        s_act &= dil[np.ix_(*parent)]
        near_s = [
            np.searchsorted(c, np.arange(n) - half / 2).clip(0, len(c) - 1)
            for c, n in zip(sidx, dims, strict=True)
        ]
        np.copyto(vol, _take3(ss, near_s), where=mask)  # in active blocks: the nearest
        # sub-block corner (copyto: no boolean gather and scatter of the slab)
        # the sub-block corners are known: then the voxels of the sub-blocks a surface reaches
        ix = np.ix_(*sidx)
        sub = vol[ix]
        sub[need] = ss[need]
        vol[ix] = sub
        known = np.zeros(dims, bool)
        known[ix] = need
        seeds = corners_any(ss > 0) & corners_any(ss <= 0)
        # and those whose centre voxel is not on the side their corners share: a sheet
        # thinner than a sub-block that passes between its corners changes no corner's sign
        # (e.g. a plate parallel to the grid), but it holds the centre when at least a
        # voxel thick along the grid's axes
        cen = np.argwhere(s_act & ~seeds & _full_size(sidx, half))
        if len(cen):
            cv = [sidx[d][cen[:, d]] + half // 2 for d in range(3)]
            val = evaluate(np.stack([axes[d][cv[d]] for d in range(3)], -1))
            vol[tuple(cv)] = val
            known[tuple(cv)] = True
            corner = ss[tuple(cen.T)]  # the low corner's sign: all corners share it
            seeds[tuple(cen[(val > 0) != (corner > 0)].T)] = True
        for layer in [0] * cut[0] + [s_act.shape[0] - 1] * cut[1]:
            # on a plane this slab shares with another, the sub-blocks the surface enters
            # from the other side: their voxels on the plane change sign (the whole grid's
            # flood would arrive from the neighbour's sub-blocks, which this slab lacks)
            _seed_from_plane(vol, s_act, seeds, ss, sidx, known, evaluate, axes, layer)
        mask = _flood_sub_blocks(vol, s_act, seeds, sidx, known, evaluate, axes)
        if shared is not None and cut[1]:  # what the next slab's first plane knows
            last = np.where(known[-1], vol[-1], np.nan).astype(np.float32)
            ci = np.ix_(cidx[1], cidx[2])
            last[ci] = np.where(np.isnan(last[ci]), cs[-1], last[ci])  # the block corners
            shared["out"] = PlaneValues(axes[1], axes[2], last)
    else:
        sel = np.argwhere(mask)
        if len(sel) == 0:
            return Mesh.concat([])
        vol[mask] = evaluate(np.stack([axes[d][sel[:, d]] for d in range(3)], -1))
    if not mask.any():
        return Mesh.concat([])
    # marching cubes makes faces only in cubes whose corners change sign, and reads the mask
    # at a cube's last corner: only those voxels need the (costly) view culling
    flat = np.flatnonzero(mask)
    flat = flat[_sign_change_at(vol, flat)]  # = mask & sign_change_corners(vol), in C order
    sel = np.stack(np.unravel_index(flat, dims), -1)
    pts = np.stack([axes[d][sel[:, d]] for d in range(3)], -1)
    ok = np.ones(len(pts), bool)
    if possible is not None:  # a voxel of an unobservable block is not observed
        blk = [
            (np.searchsorted(c, sel[:, d], side="right") - 1).clip(0, len(c) - 2)
            for d, c in enumerate(cidx)
        ]
        ok = observable[tuple(blk)]
    if views is not None or keep is not None:
        for i in range(0, len(pts), chunk * 4):
            p = torch.as_tensor(pts[i : i + chunk * 4], dtype=torch.float32, device=device)
            m = torch.as_tensor(ok[i : i + chunk * 4], device=device)
            if keep is not None:
                m &= keep(p)
            if views is not None:  # the kept voxels only
                idx = m.nonzero()[:, 0]
                hints = None
                if possible is not None:  # only the views that may observe the voxel's group
                    s_ = sel[i : i + chunk * 4][idx.cpu().numpy()]
                    g = np.ravel_multi_index(tuple(v_grp[d][s_[:, d]] for d in range(3)), gshape)
                    hints = ViewHints(torch.as_tensor(g, device=device), table)
                m[idx] = observed_mask(p[idx], views, truncation, hints)
            ok[i : i + chunk * 4] = m.cpu().numpy()
    mc_mask = np.zeros(dims, bool)
    mc_mask[tuple(sel[ok].T)] = True
    if vol.min() > 0 or vol.max() < 0 or not mc_mask.any():
        return Mesh.concat([])
    try:
        verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel,) * 3, mask=mc_mask)
    except (ValueError, RuntimeError):
        return Mesh.concat([])
    verts = verts + np.array([a[0] for a in axes])
    if len(faces) == 0:
        return Mesh.concat([])
    colors = np.full((len(verts), 3), 0.5)
    if color_fn is not None:
        cl = []
        for i in range(0, len(verts), query_chunk):
            p = torch.as_tensor(verts[i : i + query_chunk], dtype=torch.float32, device=device)
            cl.append(color_fn(p).float().cpu().numpy())
        colors = np.concatenate(cl).astype(np.float64)
    return Mesh(verts.astype(np.float64), faces.astype(np.int32), colors)
