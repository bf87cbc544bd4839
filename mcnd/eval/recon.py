"""Reconstruction metrics: Accuracy, Completion, Completion ratio (NICE-SLAM's protocol).

N points (200k by default) are sampled uniformly by area on each mesh (a
point cloud is used as is, subsampled to N). Accuracy is the mean distance
from reconstructed points to their nearest GT point, Completion the mean
distance from GT points to the nearest reconstructed point, both in cm;
Completion ratio the percentage of GT points within 5 cm of the
reconstruction. With GT cameras (intrinsics + camera-to-world poses), GT
points are first limited to what the cameras saw: inside some camera's
frustum and not occluded there (the GT mesh is raycast at <= 320 px width
from every `stride`-th camera; a point is seen when it is no further than
the rendered depth + 3 cm + 1.5 pixel footprints). By default
(cull="both") the reconstruction is culled the same way, occluded by its
own surface (a point cloud: frustum only), as Co-SLAM does, so parts of the
scene no camera saw do not count against Accuracy; cull="gt" culls GT only.
The N points of each mesh are drawn on its seen part only (rejection
sampling, `sample_visible`), so a small seen part of a large GT mesh is not
scored against a sparse cloud. Sampling alone puts a floor under both
distances (about 0.5 cm for the seen part of a synthetic room at 200k points,
3x that at 30k): compare a mesh against itself to see it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcnd.errors import InputError
from mcnd.types import Intrinsics

THRESHOLD_M = 0.05


@dataclass
class Geometry:
    """vertices (V, 3) float64; triangles (T, 3) int64, or None for a point cloud."""

    vertices: np.ndarray
    triangles: np.ndarray | None
    path: Path | None = None


def load_geometry(path: str | Path) -> Geometry:
    """A triangle mesh or, when it has no faces, a point cloud (ply, obj, off, stl, pcd ...)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    # open3d's own warnings (e.g. on an empty PLY) would precede our one-line error
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
        v = np.asarray(mesh.vertices, dtype=np.float64)
        t = np.asarray(mesh.triangles, dtype=np.int64)
        if len(t) == 0:
            pc = o3d.io.read_point_cloud(str(path))
            v = np.asarray(pc.points, dtype=np.float64)
            t = None
    if len(v) == 0:
        raise InputError(path, "no vertices or points (empty or not a mesh / point cloud file)")
    if not np.all(np.isfinite(v)):
        raise InputError(path, "non-finite vertex coordinates")
    return Geometry(v, t, path)


def sample_surface(geom: Geometry, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniform by area on the triangles (or n of the points of a cloud)."""
    if geom.triangles is None:
        v = geom.vertices
        return v if len(v) <= n else v[rng.choice(len(v), n, replace=False)]
    return _sample_triangles(*_triangle_table(geom), n, rng)


def _triangle_table(geom: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """The corners (T, 3, 3) of a mesh's triangles and their area CDF (T,), for
    _sample_triangles (sample_visible draws its batches from one table)."""
    tri = geom.vertices[geom.triangles]  # (T, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError(geom.path, "mesh has zero surface area")
    # Generator.choice(T, n, p=area / total) draws rng.random(n) into this CDF (numpy 2.x)
    cdf = (area / total).cumsum()
    cdf /= cdf[-1]
    return tri, cdf


def _sample_triangles(
    tri: np.ndarray, cdf: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """(n, 3) points uniform by area on triangles tri (T, 3, 3) with area CDF cdf (T,):
    the same points, from the same draws of rng, as rng.choice(T, n, p=area / total) and
    barycentric weights (the random keys are looked up in sorted order, which is faster)."""
    u = rng.random(n)
    order = np.argsort(u)
    pick = np.empty(n, np.int64)
    pick[order] = cdf.searchsorted(u[order], side="right")
    r1, r2 = rng.uniform(size=(2, n))
    s = np.sqrt(r1)
    a, b, c = 1 - s, s * (1 - r2), s * r2
    t = np.take(tri, pick, axis=0)
    return a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2]


def sample_visible(
    geom: Geometry, n: int, rng: np.random.Generator, seen, max_factor: int = 40
) -> tuple[np.ndarray, float]:
    """(<= n, 3) points uniform by area on the SEEN part of the surface, and that part's share.

    seen: (M, 3) -> (M,) bool (e.g. `visible_mask`). Points are drawn on the whole surface
    and the unseen ones rejected until n are kept (batches sized by the share seen so far,
    at most max_factor x n drawn), so the seen part gets n points however small it is:
    culling one batch of n would leave a sparse cloud there, whose spacing floors
    Accuracy. A point cloud is culled once, as it is."""
    if geom.triangles is None:
        pts = sample_surface(geom, n, rng)
        keep = seen(pts)
        return pts[keep], float(keep.mean()) if len(keep) else 0.0
    table = _triangle_table(geom)
    kept, drawn, hits, batch = [], 0, 0, n
    while hits < n and drawn < max_factor * n:
        pts = _sample_triangles(*table, batch, rng)
        keep = seen(pts)
        drawn, hits = drawn + batch, hits + int(keep.sum())
        kept.append(pts[keep])
        share = max(hits / drawn, 1.0 / max_factor)
        batch = min(int(np.ceil(1.2 * (n - hits) / share)) + 1, max_factor * n - drawn)
    return np.concatenate(kept)[:n], hits / drawn


def visible_mask(
    points: np.ndarray,
    occluder: Geometry,
    intr: Intrinsics,
    poses: list[np.ndarray],
    stride: int = 5,
    tol_m: float = 0.03,
    max_width: int = 320,
    far_m: float = 10.0,
    depth_cache: dict[int, np.ndarray] | None = None,
) -> np.ndarray:
    """(N,) bool: the point is in some camera's frustum and not occluded by `occluder`.

    poses: camera-to-world (4, 4), OpenCV axes; every `stride`-th is used.
    An occluder without triangles (a point cloud) occludes nothing. depth_cache:
    camera index -> the occluder's (H, W) depth from it, filled as cameras are
    rendered and read by later calls with the same occluder, cameras and arguments
    (sample_visible asks in batches: each camera is ray cast once).
    """
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    rc = None

    def scene():
        r = o3d.t.geometry.RaycastingScene()
        r.add_triangles(
            o3d.core.Tensor(occluder.vertices.astype(np.float32)),
            o3d.core.Tensor(occluder.triangles.astype(np.uint32)),
        )
        return r

    cache = {} if depth_cache is None else depth_cache
    if intr.width > max_width:
        intr = intr.scaled(max_width, max(1, round(intr.height * max_width / intr.width)))
    W, H = intr.width, intr.height
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((H, W))], -1)
    seen = np.zeros(len(points), bool)
    if len(points) == 0:
        return seen
    cells = _CellGrid.of(points)
    with threadpool_limits(1, user_api="blas"):  # skinny products: more threads only spin
        for ci, T in enumerate(poses[::stride]):
            R, c = T[:3, :3], T[:3, 3]
            # only the unseen points in cells that may meet the frustum: the others fail
            # the test below for this camera anyway (`_CellGrid.may_see`)
            todo = np.flatnonzero(cells.may_see(R, c, intr, far_m)[cells.cell] & ~seen)
            if len(todo) == 0:
                continue
            depth = cache.get(ci)
            if depth is None and occluder.triangles is not None:
                rc = scene() if rc is None else rc
                rays = np.concatenate([np.broadcast_to(c, (H, W, 3)), dirs_cam @ R.T], -1)
                hit = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
                depth = cache[ci] = hit["t_hit"].numpy()
            elif depth is None:
                depth = np.full((H, W), np.inf)
            # camera coordinates (x, y, z) = (points - c) R; the pixel only for the points
            # in front (most of a room is behind or beside a camera)
            cam = (points[todo] - c) @ R
            z = cam[:, 2]
            fr = np.flatnonzero((z > 1e-3) & (z < far_m))
            zf = z[fr]
            pu = np.round(intr.fx * cam[fr, 0] / zf + intr.cx).astype(np.int64)
            pv = np.round(intr.fy * cam[fr, 1] / zf + intr.cy).astype(np.int64)
            inside = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
            idx = fr[inside]
            d = depth[pv[inside], pu[inside]]
            ok = ~np.isfinite(d) | (z[idx] <= d + tol_m + 1.5 * z[idx] / intr.fx)
            seen[todo[idx[ok]]] = True
    return seen


@dataclass
class _CellGrid:
    """Points binned into cubes of `size` m, for visible_mask to skip, camera by camera,
    the cubes wholly outside the frustum.

    cell: (N,) each point's cube (flat index); used: (C,) the cubes holding points;
    corners: (C * 8, 3) their corners, padded by `pad` m (float rounding of the binning)."""

    cell: np.ndarray
    used: np.ndarray
    corners: np.ndarray
    n_cells: int

    @classmethod
    def of(
        cls, points: np.ndarray, size: float = 0.25, pad: float = 1e-3, max_cells: int = 1 << 22
    ) -> _CellGrid:
        """points: (N >= 1, 3) finite. Cubes of `size` m, or larger (x2, x4 ...) where the
        points' box would hold more than max_cells of them."""
        lo = points.min(0)
        while np.prod(np.floor((points.max(0) - lo) / size) + 1) > max_cells:
            size *= 2
        ijk = np.floor((points - lo) / size).astype(np.int64)
        dims = ijk.max(0) + 1
        cell = np.ravel_multi_index(ijk.T, dims)
        n_cells = int(np.prod(dims))
        used = np.flatnonzero(np.bincount(cell, minlength=n_cells))
        u = np.stack(np.unravel_index(used, dims), -1)  # (C, 3)
        offs = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        corners = lo + (u[:, None] + offs) * size + (2 * offs - 1) * pad  # (C, 8, 3)
        return cls(cell, used, corners.reshape(-1, 3), n_cells)

    def may_see(self, R: np.ndarray, c: np.ndarray, intr: Intrinsics, far_m: float) -> np.ndarray:
        """(n_cells,) bool: False for the cubes whose every point fails visible_mask's
        frustum test for the camera (R, c): z in (1e-3, far_m), the rounded pixel in the
        W x H image. Each bound is affine in the point, so a cube is outside it when its 8
        corners are (the pad keeps a margin >= 1 mm, i.e. >= fx * 1 mm pixel-metres
        against rounding; a point behind the camera fails the z bound instead)."""
        x, y, z = ((self.corners - c) @ R).reshape(-1, 8, 3).transpose(2, 0, 1)
        out = (z < 1e-3).all(1) | (z > far_m).all(1)
        # fx x / z + cx < -0.5 (pixel column < 0) and > W - 0.5 (>= W), times z > 0
        out |= (intr.fx * x + (intr.cx + 0.5) * z < 0).all(1)
        out |= (intr.fx * x + (intr.cx - intr.width + 0.5) * z > 0).all(1)
        out |= (intr.fy * y + (intr.cy + 0.5) * z < 0).all(1)
        out |= (intr.fy * y + (intr.cy - intr.height + 0.5) * z > 0).all(1)
        may = np.zeros(self.n_cells, bool)
        may[self.used[~out]] = True
        return may


@dataclass
class MeshResult:
    """Accuracy / Completion (cm), Completion ratio (% of GT points within threshold)."""

    accuracy_cm: float
    completion_cm: float
    completion_ratio_pct: float
    threshold_cm: float
    points: int  # asked per mesh
    rec_points: int  # used
    gt_points: int  # used (after culling)
    culled: str  # none, gt, or both
    cameras: int  # cameras used for culling (0 without)
    gt_seen_pct: float = 100.0  # share of the GT surface (by area) the cameras saw

    def to_dict(self) -> dict:
        return dict(vars(self))


def mesh_metrics(
    rec_pts: np.ndarray, gt_pts: np.ndarray, threshold_m: float = THRESHOLD_M, **info
) -> MeshResult:
    """Metrics between two point sets (N, 3) and (M, 3)."""
    from scipy.spatial import cKDTree

    if len(rec_pts) == 0 or len(gt_pts) == 0:
        raise InputError("mesh", "no points to compare (empty reconstruction or all GT culled)")
    gt_tree, rec_tree = cKDTree(gt_pts), cKDTree(rec_pts)
    # each set queried in the other tree's leaf order (neighbouring queries one after the
    # other: 3x faster than in sampling order); the same distances
    d_acc, d_comp = np.empty(len(rec_pts)), np.empty(len(gt_pts))
    d_acc[rec_tree.indices] = gt_tree.query(rec_pts[rec_tree.indices])[0]
    d_comp[gt_tree.indices] = rec_tree.query(gt_pts[gt_tree.indices])[0]
    return MeshResult(
        accuracy_cm=float(d_acc.mean() * 100),
        completion_cm=float(d_comp.mean() * 100),
        completion_ratio_pct=float(np.mean(d_comp < threshold_m) * 100),
        threshold_cm=threshold_m * 100,
        rec_points=len(rec_pts),
        gt_points=len(gt_pts),
        **info,
    )


def evaluate_mesh(
    rec: str | Path | Geometry,
    gt: str | Path | Geometry,
    points: int = 200_000,
    cameras: tuple[Intrinsics, list[np.ndarray]] | None = None,
    cull_stride: int = 5,
    cull: str = "both",
    threshold_m: float = THRESHOLD_M,
    seed: int = 0,
    transform: np.ndarray | None = None,
) -> MeshResult:
    """Accuracy, Completion, Completion ratio of a reconstruction against GT (see module doc).

    transform (4, 4): a rigid move of the reconstruction first (a map in a SLAM frame
    brought onto the GT frame by its trajectory's SE(3) alignment)."""
    if points < 1:
        raise InputError("--points", f"must be positive, got {points}")
    if cull not in ("both", "gt"):
        raise InputError("--cull", f"must be both or gt, got {cull!r}")
    rec_g = rec if isinstance(rec, Geometry) else load_geometry(rec)
    gt_g = gt if isinstance(gt, Geometry) else load_geometry(gt)
    if transform is not None:
        T = np.asarray(transform, np.float64)
        rec_g = Geometry(rec_g.vertices @ T[:3, :3].T + T[:3, 3], rec_g.triangles, rec_g.path)
    rng = np.random.default_rng(seed)
    n_cams, gt_seen = 0, 1.0
    if cameras is None:
        rec_pts = sample_surface(rec_g, points, rng)
        gt_pts = sample_surface(gt_g, points, rng)
    else:
        intr, poses = cameras
        n_cams = len(poses[::cull_stride])
        if gt_g.triangles is None:
            raise InputError(gt_g.path, "culling by cameras needs a GT mesh, got a point cloud")

        def seen_by(g: Geometry):
            cache: dict[int, np.ndarray] = {}  # this occluder's depth per camera, once
            return lambda p: visible_mask(p, g, intr, poses, stride=cull_stride, depth_cache=cache)

        if cull == "both":
            rec_pts, _ = sample_visible(rec_g, points, rng, seen_by(rec_g))
        else:
            rec_pts = sample_surface(rec_g, points, rng)
        gt_pts, gt_seen = sample_visible(gt_g, points, rng, seen_by(gt_g))
    return mesh_metrics(
        rec_pts,
        gt_pts,
        threshold_m,
        points=points,
        culled="none" if cameras is None else cull,
        cameras=n_cams,
        gt_seen_pct=100.0 * gt_seen,
    )
