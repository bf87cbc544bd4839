"""Mesh extraction: marching cubes on the field's SDF, coloured by the colour decoder,
with unobserved space culled (a voxel must lie inside some keyframe frustum, in
front of or just behind the depth that keyframe observed).

The SDF is evaluated coarse-to-fine: block corners first, then the corners of
the half-size sub-blocks inside the blocks near a surface, then only the voxels
of sub-blocks near a surface, so a room at 2 cm costs a fraction of its full grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from mcnd.field.bounds import Box


@dataclass
class Mesh:
    """vertices (V, 3) float64 world metres, faces (F, 3) int32, colors (V, 3) float64 [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    def write_ply(self, path) -> None:
        """Binary little-endian PLY: float xyz, uchar rgb per vertex, int32 triangles.

        Written here rather than by open3d, which refuses (writes nothing) for a
        mesh with no vertices, a legitimate result of an untrained field.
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
        with open(path, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(vert.tobytes())
            fh.write(face.tobytes())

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


def observed_mask(points: torch.Tensor, views: ViewSet, truncation: float) -> torch.Tensor:
    """(N, 3) world points -> (N,) bool: inside some view's frustum with valid depth there
    and no further than depth + truncation (space behind observed surfaces is unseen)."""
    N = points.shape[0]
    seen = torch.zeros(N, dtype=torch.bool, device=points.device)
    todo = torch.arange(N, device=points.device)  # points not yet seen by any view
    h, w = views.depth.shape[1:]
    for i in range(views.w2c.shape[0]):
        if todo.numel() == 0:
            break
        p = points[todo]
        pc = p @ views.w2c[i, :3, :3].T + views.w2c[i, :3, 3]
        z = pc[:, 2]
        zs = z.clamp(min=1e-6)
        u = (pc[:, 0] / zs * views.K[0, 0] + views.K[0, 2] - views.offset) / views.stride
        v = (pc[:, 1] / zs * views.K[1, 1] + views.K[1, 2] - views.offset) / views.stride
        ui, vi = u.round().long(), v.round().long()
        inside = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        d = torch.zeros_like(z)
        d[inside] = views.depth[i][vi[inside], ui[inside]]
        ok = inside & (d > 0) & (z <= d + truncation)
        seen[todo[ok]] = True
        todo = todo[~ok]
    return seen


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


def block_voxels(active: np.ndarray, idx: list[np.ndarray], dims: list[int]) -> np.ndarray:
    """(Bx, By, Bz) bool blocks, block b of axis d spanning voxels idx[d][b]..idx[d][b + 1]
    (idx[d]: increasing corner indices from 0 to dims[d] - 1) -> dims bool: the voxels of
    the active blocks, their faces included."""
    owners = []
    for c, n in zip(idx, dims, strict=True):
        i = np.arange(n)
        b = (np.searchsorted(c, i, side="right") - 1).clip(0, len(c) - 2)
        # voxel i lies in block b; on a corner between two blocks, also in block b - 1
        owners.append((b, np.where((i == c[b]) & (b > 0), b - 1, b)))
    out = np.zeros(dims, bool)
    for bx in owners[0]:
        for by in owners[1]:
            for bz in owners[2]:
                out |= active[np.ix_(bx, by, bz)]
    return out


def _grid_axes(box: Box, voxel: float) -> list[np.ndarray]:
    return [np.arange(lo, hi + 1e-9, voxel) for lo, hi in zip(box.lo, box.hi, strict=True)]


@torch.no_grad()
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
) -> Mesh:
    """Marching cubes of sdf_fn's zero level inside `box` at `voxel` metres.

    sdf_fn: (M, 3) world -> (M,) sdf (any positive scale, 0 at surfaces);
    color_fn: (M, 3) world -> (M, 3) rgb or None; views: cull unobserved
    voxels; keep: (M, 3) -> (M,) bool extra mask (inside some submap box).
    block: voxels a coarse block spans (a block is active when a corner has
    |sdf| < 0.95 or its corners' signs differ); an even block is split into
    sub-blocks of block // 2, active when a corner has |sdf| < sub_near or their
    signs differ (0: no sub-blocks, every voxel of an active block evaluated).
    max_voxels: a larger grid is cut along x into slabs of at most about this
    many voxels, whole blocks thick, sharing their boundary planes; each is
    meshed on its own (memory is bounded by a slab, not the room) and the
    vertices on the shared planes are welded: one surface.
    """
    axes = _grid_axes(box, voxel)
    dims = [len(a) for a in axes]
    if min(dims) < 2:
        return Mesh.concat([])
    step = max(block, (max_voxels // (dims[1] * dims[2])) // block * block)
    parts, planes = [], []
    for s in range(0, dims[0] - 1, step):
        e = min(s + step, dims[0] - 1)
        slab = [axes[0][s : e + 1], axes[1], axes[2]]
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
            )  # fmt: skip
        )
        if e < dims[0] - 1:
            planes.append(axes[0][e])
    return _weld(Mesh.concat(parts), planes, voxel) if len(parts) > 1 else parts[0]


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
    if len(sel):
        key = np.round(v[sel] / tol).astype(np.int64)
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        idx[sel] = sel[first[inv.reshape(-1)]]
    used, new_idx = np.unique(idx, return_inverse=True)
    faces = new_idx.reshape(-1)[mesh.faces].astype(np.int32)
    return Mesh(v[used], faces, mesh.colors[used])


def _extract_grid(
    sdf_fn, color_fn, axes, voxel, views, truncation, keep, block, chunk, device, sub_near
) -> Mesh:
    """extract_mesh on one grid: axes, the (X,), (Y,), (Z,) world coordinates of its voxels."""
    from skimage.measure import marching_cubes

    dims = [len(a) for a in axes]

    def evaluate(pts: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(pts), chunk):
            p = torch.as_tensor(pts[i : i + chunk], dtype=torch.float32, device=device)
            out.append(sdf_fn(p).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    # coarse pass on block corners
    cidx = [np.unique(np.r_[np.arange(0, n, block), n - 1]) for n in dims]
    cg = np.stack(np.meshgrid(*[a[i] for a, i in zip(axes, cidx, strict=True)], indexing="ij"), -1)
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
    # a block's half-diagonal must stay under the truncation so that any surface in it
    # leaves some corner with |sdf| < 1; no dilation is needed then
    dil = active
    # unevaluated voxels take their nearest block corner's value (keeps signs consistent)
    near_c = [
        np.searchsorted(c, np.arange(n) - block / 2).clip(0, len(c) - 1)
        for c, n in zip(cidx, dims, strict=True)
    ]
    vol = cs[np.ix_(*near_c)].astype(np.float32)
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
        near_s = [
            np.searchsorted(c, np.arange(n) - half / 2).clip(0, len(c) - 1)
            for c, n in zip(sidx, dims, strict=True)
        ]
        vol[mask] = ss[np.ix_(*near_s)][mask]  # in active blocks: the nearest sub-block corner
        mask = block_voxels(s_act, sidx, dims)
    sel = np.argwhere(mask)
    if len(sel) == 0:
        return Mesh.concat([])
    pts = np.stack([axes[d][sel[:, d]] for d in range(3)], -1)
    vol[mask] = evaluate(pts)
    # marching cubes makes faces only in cubes whose corners change sign, and reads the mask
    # at a cube's last corner: only those voxels need the (costly) view culling
    cand = mask & sign_change_corners(vol)
    sel = np.argwhere(cand)
    pts = np.stack([axes[d][sel[:, d]] for d in range(3)], -1)
    ok = np.ones(len(pts), bool)
    if views is not None or keep is not None:
        for i in range(0, len(pts), chunk * 4):
            p = torch.as_tensor(pts[i : i + chunk * 4], dtype=torch.float32, device=device)
            m = torch.ones(p.shape[0], dtype=torch.bool, device=device)
            if views is not None:
                m &= observed_mask(p, views, truncation)
            if keep is not None:
                m &= keep(p)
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
        for i in range(0, len(verts), chunk):
            p = torch.as_tensor(verts[i : i + chunk], dtype=torch.float32, device=device)
            cl.append(color_fn(p).float().cpu().numpy())
        colors = np.concatenate(cl).astype(np.float64)
    return Mesh(verts.astype(np.float64), faces.astype(np.int32), colors)
