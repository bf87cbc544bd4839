"""The global map: one surface from several agents' fields in the global frame.

Each agent's field speaks where that agent observed; a point's weight for
an agent falls smoothly from 1 (seen by its keyframes, near their cameras)
to 0 (outside every frustum of its keyframes), so overlaps blend and no
field answers for space its agent never saw:

    w_k(x) = views_k(x) / (views_k(x) + 1) * exp(-(dist_k(x) / sigma)^2)

with views_k the number of agent k's keyframes that saw x (in the frustum, within
the depth range and, given the depth they observed, not behind it by more than the
truncation: a field is trained only where its agent's rays went, so space its
agent's cameras looked at through a wall is not its to answer), dist_k the
distance to the nearest of those cameras. The
blended SDF is sum_k w_k s_k / sum_k w_k (free space where no agent saw).

Floaters: a field answers for its agent's frusta, but it is trained only near the
surfaces its agent observed; between them (seams, occluded space inside a frustum)
its zero level can leave stray sheets. The mesh keeps only what lies within
keep_near_m of a surface some agent observed (its keyframes' depth, or a peer's
depth rendered from its field). Measured (bench/fusion.py's 100-frame run, the
merge of its run folder at 4 cm): Acc 1.12 -> 0.94 cm, Comp 1.14 -> 1.11 cm,
CR 98.6 -> 98.9 % at 5 cm (3 cm: Acc 0.91 but Comp 1.28; 8 cm: 1.01 / 1.12).

On the 300-frame run (`mcnd merge` of its run folder, Acc / Comp cm / CR %, TSDF with
GT poses 0.97 / 1.05 / 99.4), 4 cm: 1.09 / 1.29 / 98.5 in 30 CPU s before; weights
counting only cameras that saw a point 1.09 / 1.29 (17 s); every depth pixel as
support 1.10 / 1.27; weights on a lattice near observed points 1.08 / 1.26 / 98.8 in
7.9 s. At 2 cm: 1.10 / 1.27 / 98.6 in 159 s before, 1.09 / 1.25 / 98.8 in 30 s.

The representation choice ("room for the other's space", issue 9): an
agent does not grow its own field into the peer's space; the global map
queries the peer's field there (rebuilt from the weights received). That
costs no parameters and no training of space the agent never saw, and the
peer's own field is the best model of what the peer saw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcnd.collab.region import DepthViews, in_frusta
from mcnd.field.hybrid import FieldOutput


@dataclass
class AgentView:
    """One agent's part of the global map: its field in the global frame and its cameras.

    query: global-frame field (e.g. a FrameQuery); c2w (M, 4, 4) its keyframe poses in
    the global frame; K (3, 3), width, height, near_m, far_m: its camera."""

    agent: int
    query: object
    c2w: np.ndarray
    K: np.ndarray
    width: int
    height: int
    near_m: float
    far_m: float
    depth: DepthViews | None = None

    def weight(self, x: np.ndarray, sigma_m: float = 3.0) -> np.ndarray:
        """(N,) blending weight of this agent at global points x (N, 3)."""
        if not len(self.c2w):
            return np.zeros(len(x))
        views = in_frusta(
            x, self.c2w, self.K, self.width, self.height, self.near_m, self.far_m, self.depth
        )
        from scipy.spatial import cKDTree

        # nearest camera centre: a k-d tree, 20x faster than all point-camera distances
        dist = cKDTree(self.c2w[:, :3, 3]).query(x)[0]
        return views / (views + 1.0) * np.exp(-((dist / sigma_m) ** 2))


@dataclass
class WeightLattice:
    """The agents' blending weights on a regular lattice, read back trilinearly: weights
    (A, X, Y, Z) float32 at lo + spacing * (i, j, k). The weight of a point is a count
    of keyframes (hundreds) for every query point of a mesh (millions); on the lattice
    it is computed once per lattice point (spacing 2 voxels: an eighth of the queries,
    measured 64 % of the 300-frame global mesh's CPU time before). It is smooth at the
    scale of a lattice cell, which is what a blend wants."""

    lo: np.ndarray
    spacing: float
    weights: np.ndarray

    @staticmethod
    def build(
        parts: list[AgentView],
        box,
        spacing: float,
        sigma_m: float,
        near: np.ndarray | None = None,
        reach_m: float = 0.0,
    ) -> WeightLattice:
        """Weights at the lattice points of `box`; with `near` (P, 3), only at those within
        reach_m (and a cell) of a point of it, 0 elsewhere: a surface can only be meshed
        near observed points (the global mesh keeps nothing farther than keep_near_m), and
        weight 0 reads as free space."""
        from scipy.ndimage import binary_dilation

        lo = np.asarray(box.lo, np.float64)
        n = np.maximum(np.ceil((np.asarray(box.hi) - lo) / spacing).astype(int) + 1, 2)
        todo = np.ones(n, bool)
        if near is not None:
            todo[:] = False
            c = np.rint((near - lo) / spacing).astype(np.int64)
            c = c[((c >= 0) & (c < n)).all(1)]
            todo[tuple(c.T)] = True
            r = int(np.ceil(reach_m / spacing)) + 1
            todo = binary_dilation(todo, np.ones((3, 3, 3), bool), iterations=r)
        idx = np.argwhere(todo)
        g = lo + spacing * idx
        W = np.zeros((len(parts), *n), np.float32)
        for k, p in enumerate(parts):
            W[k][tuple(idx.T)] = p.weight(g, sigma_m)
        return WeightLattice(lo, float(spacing), W)

    def at(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) points -> (N, A) weights (trilinear; points outside read the border)."""
        A, *n = self.weights.shape
        f = (x - self.lo) / self.spacing
        i0 = np.floor(f).astype(np.int64)
        i0 = np.clip(i0, 0, np.array(n) - 2)
        t = np.clip(f - i0, 0.0, 1.0)
        out = np.zeros((len(x), A))
        for dx in (0, 1):
            wx = t[:, 0] if dx else 1 - t[:, 0]
            for dy in (0, 1):
                wy = t[:, 1] if dy else 1 - t[:, 1]
                for dz in (0, 1):
                    wz = t[:, 2] if dz else 1 - t[:, 2]
                    c = self.weights[:, i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]  # (A, N)
                    out += (wx * wy * wz)[:, None] * c.T
        return out


def blended_query(
    parts: list[AgentView], sigma_m: float = 3.0, lattice: WeightLattice | None = None
):
    """A query over the global frame that blends the agents' fields by their weights
    (exact at each point, or read from `lattice`)."""

    @torch.no_grad()
    def query(x: torch.Tensor, with_color: bool = True, color_mask=None) -> FieldOutput:
        xn = x.detach().cpu().double().numpy()
        if lattice is not None:
            W = lattice.at(xn)
        else:
            W = np.stack([p.weight(xn, sigma_m) for p in parts], 1)  # (N, A)
        total = W.sum(1)
        sdf = torch.ones(len(x), dtype=x.dtype, device=x.device)
        rgb = torch.zeros(len(x), 3, dtype=x.dtype, device=x.device) if with_color else None
        seen = total > 1e-6
        if not seen.any():
            return FieldOutput(sdf, rgb)
        idx = torch.from_numpy(np.nonzero(seen)[0]).to(x.device)
        xs = x[idx]
        acc_s = torch.zeros(len(idx), dtype=x.dtype, device=x.device)
        acc_c = torch.zeros(len(idx), 3, dtype=x.dtype, device=x.device) if with_color else None
        Wt = torch.from_numpy(W[seen] / total[seen, None]).to(x)
        for k, p in enumerate(parts):
            m = Wt[:, k] > 0
            if not bool(m.any()):
                continue
            out = p.query(xs[m], with_color=with_color)
            acc_s[m] += Wt[m, k] * out.sdf
            if with_color:
                acc_c[m] += Wt[m, k, None] * out.rgb
        sdf[idx] = acc_s
        if with_color:
            rgb[idx] = acc_c
        return FieldOutput(sdf, rgb)

    return query


def observed_support(parts: list[AgentView], dtype=torch.float32):
    """What the agents observed, for the global mesh: the points (P, 3) of every part's
    depth (each pixel of its grid, global frame) and one ViewSet of all their views.
    Every part needs its depth, all on one camera and grid (else InputError).

    Every pixel, not every other: at 3 m a store pixel spans ~5 cm, and with one point
    in four the 5 cm keep rule cut holes in far walls (300-frame run, merge at 4 cm:
    Comp 1.285 -> 1.268 cm with every pixel)."""
    from mcnd.collab.merge import grid_K
    from mcnd.collab.region import backproject_depths
    from mcnd.errors import InputError
    from mcnd.mesh.extract import ViewSet

    ref = parts[0]
    for p in parts:
        if p.depth is None:
            raise InputError(f"agent{p.agent}", "no depth for its views: nothing observed")
        same = p.depth.depth.shape[1:] == ref.depth.depth.shape[1:]
        same &= p.depth.stride == ref.depth.stride and p.depth.offset == ref.depth.offset
        if not same or not np.allclose(p.K, ref.K):
            raise InputError(
                f"agent{p.agent}", "agents with different cameras cannot share one view set yet"
            )
    c2w = np.concatenate([p.c2w for p in parts])
    depth = np.concatenate([p.depth.depth for p in parts]).astype(np.float32)
    pts = backproject_depths(depth, c2w, grid_K(ref.K, ref.depth.stride), stride=1)[0]
    views = ViewSet(
        torch.tensor(ref.K, dtype=dtype),
        torch.tensor(np.linalg.inv(c2w), dtype=dtype),
        torch.from_numpy(depth),
        ref.depth.stride,
        ref.depth.offset,
    )
    return pts, views


def free_space_votes(
    points: np.ndarray, c2w: np.ndarray, depth: np.ndarray, K: np.ndarray, margin_m: float
) -> np.ndarray:
    """(N,) int: how many of the views c2w (M, 4, 4), with their depth (M, h, w) on the
    pixel grid of camera K (3, 3) (0 = no depth), saw through each point (N, 3): the point
    projects into the view, in front of the camera, and the view's depth at its pixel is
    more than margin_m beyond it (the view's ray passed the point and ended farther on,
    so the point is free space to that sensor)."""
    votes = np.zeros(len(points), np.int64)
    if not len(points) or not len(c2w):
        return votes
    M, h, w = depth.shape
    w2c = np.linalg.inv(np.asarray(c2w, np.float64)).astype(np.float32)
    p = np.asarray(points, np.float32)
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    for m in range(M):
        q = p @ w2c[m, :3, :3].T + w2c[m, :3, 3]
        z = q[:, 2]
        ok = z > 1e-3
        zs = np.where(ok, z, 1.0)
        u = np.rint(fx * q[:, 0] / zs + cx)
        v = np.rint(fy * q[:, 1] / zs + cy)
        ok &= (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        ui = np.clip(u, 0, w - 1).astype(np.int64)
        vi = np.clip(v, 0, h - 1).astype(np.int64)
        d = depth[m][vi, ui]
        votes += ok & (d > 0) & (z < d - margin_m)
    return votes


def blended_mesh(
    parts: list[AgentView],
    points: np.ndarray,
    views,
    voxel_m: float,
    truncation_m: float,
    sigma_m: float = 3.0,
    device="cpu",
    keep_near_m: float = 0.05,
):
    """Marching cubes of the blended field of `parts` around `points` (N, 3), the observed
    surface of all agents (global frame), culled to `views` (a mesh.extract.ViewSet of
    every agent's keyframes in the global frame, with their depth: sensor depth for the
    own keyframes, or depth rendered from a peer's field at its keyframes); vertices
    farther than keep_near_m from every point of `points` go, with their faces (0: all
    kept)."""
    from mcnd.field.bounds import Box
    from mcnd.mesh.extract import Mesh, extract_mesh

    if not len(points) or not parts:
        return Mesh.concat([])
    box = Box(points.min(0) - 2 * voxel_m, points.max(0) + 2 * voxel_m)
    lattice = WeightLattice.build(parts, box, max(2 * voxel_m, 0.08), sigma_m, points, truncation_m)
    query = blended_query(parts, sigma_m, lattice)
    mesh = extract_mesh(
        lambda x: query(x, with_color=False).sdf,
        lambda x: query(x).rgb,
        box,
        voxel_m,
        views,
        truncation_m,
        device=device,
    )
    if keep_near_m <= 0 or not len(mesh.vertices):
        return mesh
    from scipy.spatial import cKDTree

    near = cKDTree(points).query(mesh.vertices, distance_upper_bound=keep_near_m)[0]
    return keep_vertices(mesh, np.isfinite(near))


def keep_vertices(mesh, keep: np.ndarray):
    """The mesh with only the vertices keep (V,) bool and the faces all of whose corners
    are kept (indices renumbered)."""
    from mcnd.mesh.extract import Mesh

    new = np.cumsum(keep) - 1
    faces = mesh.faces[keep[mesh.faces].all(1)]
    return Mesh(mesh.vertices[keep], new[faces].astype(np.int32), mesh.colors[keep])
