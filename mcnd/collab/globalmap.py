"""The global map: one surface from several agents' fields in the global frame.

Each agent's field speaks where that agent observed; a point's weight for
an agent falls smoothly from 1 (seen by its keyframes, near their cameras)
to 0 (outside every frustum of its keyframes), so overlaps blend and no
field answers for space its agent never saw:

    w_k(x) = views_k(x) / (views_k(x) + 1) * exp(-(dist_k(x) / sigma)^2)

with views_k the number of agent k's keyframes whose frustum holds x within
the depth range, dist_k the distance to the nearest of those cameras. The
blended SDF is sum_k w_k s_k / sum_k w_k (free space where no agent saw).

Floaters: a field answers for its agent's frusta, but it is trained only near the
surfaces its agent observed; between them (seams, occluded space inside a frustum)
its zero level can leave stray sheets. The mesh keeps only what lies within
keep_near_m of a surface some agent observed (its keyframes' depth, or a peer's
depth rendered from its field). Measured (bench/fusion.py's 100-frame run, the
merge of its run folder at 4 cm): Acc 1.12 -> 0.94 cm, Comp 1.14 -> 1.11 cm,
CR 98.6 -> 98.9 % at 5 cm (3 cm: Acc 0.91 but Comp 1.28; 8 cm: 1.01 / 1.12).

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

from mcnd.collab.region import in_frusta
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

    def weight(self, x: np.ndarray, sigma_m: float = 3.0) -> np.ndarray:
        """(N,) blending weight of this agent at global points x (N, 3)."""
        if not len(self.c2w):
            return np.zeros(len(x))
        views = in_frusta(x, self.c2w, self.K, self.width, self.height, self.near_m, self.far_m)
        from scipy.spatial import cKDTree

        # nearest camera centre: a k-d tree, 20x faster than all point-camera distances
        dist = cKDTree(self.c2w[:, :3, 3]).query(x)[0]
        return views / (views + 1.0) * np.exp(-((dist / sigma_m) ** 2))


def blended_query(parts: list[AgentView], sigma_m: float = 3.0):
    """A query over the global frame that blends the agents' fields by their weights."""

    @torch.no_grad()
    def query(x: torch.Tensor, with_color: bool = True, color_mask=None) -> FieldOutput:
        xn = x.detach().cpu().double().numpy()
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
    query = blended_query(parts, sigma_m)
    box = Box(points.min(0) - 2 * voxel_m, points.max(0) + 2 * voxel_m)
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
