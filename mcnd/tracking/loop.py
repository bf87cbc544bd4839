"""Intra-agent loop closure: find historical keyframes covisible again, and
the global correction (pose graph, then global DBA) when a loop edge
disagrees with the current estimate.

Two candidate searches: `loop_candidates`, keyframes covisible by the current pose
estimates (mean rigid flow below a limit), which misses a loop whose drift has grown past
that limit (43 cm at ~2 m depth is ~40 px at 320x240); and `appearance_candidates`,
keyframes whose global descriptor (mcnd.collab.descriptors, VLAD, 512 bytes) is most
similar, among those the drift could have put where the current keyframe is: within
`drift` x the estimated path travelled since them and looking the same way (so a
repeated texture far along the path is never proposed)."""

from __future__ import annotations

import numpy as np
import torch

from mcnd.collab.descriptors import similarity_matrix
from mcnd.geometry import se3
from mcnd.tracking import dba
from mcnd.tracking.covisibility import rigid_flow, suppress_neighbours
from mcnd.tracking.posegraph import pose_graph_optimise


def loop_candidates(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    grid: torch.Tensor,
    cam: dba.Camera,
    new: int,
    historical: list[int],
    width: int,
    height: int,
    max_flow_px: float,
    radius: int,
    limit: int,
) -> list[int]:
    """Historical keyframe ids covisible with keyframe `new` (mean rigid flow
    below max_flow_px in both directions), best first, neighbour-suppressed."""
    if not historical:
        return []
    h = torch.tensor(historical, dtype=torch.long, device=G.device)
    n = torch.full_like(h, new)
    sub = slice(None, None, 4)  # every 4th grid point is plenty for a mean flow
    z, rays, grid = z[:, sub], rays[sub], grid[sub]
    fwd = rigid_flow(G, z, rays, grid, cam, n, h, width, height)
    bwd = rigid_flow(G, z, rays, grid, cam, h, n, width, height)
    score = torch.maximum(fwd.mean_flow, bwd.mean_flow)
    cands = [
        (float(s), k) for s, k in zip(score.tolist(), historical, strict=True) if s < max_flow_px
    ]
    return suppress_neighbours(cands, radius, limit)


def keyframe_path(G: torch.Tensor) -> np.ndarray:
    """(N,) estimated distance travelled (m) from keyframe 0 to each keyframe of the
    (N, 4, 4) w2c poses: the cumulative sum of the steps between consecutive centres."""
    c = camera_centres(G)
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def camera_centres(G: torch.Tensor) -> np.ndarray:
    """(N, 3) camera centres (world) of (N, 4, 4) w2c poses."""
    g = G.detach().cpu().numpy()
    return -np.einsum("nji,nj->ni", g[:, :3, :3], g[:, :3, 3])


def appearance_candidates(
    descriptors,
    G: torch.Tensor,
    path: np.ndarray,
    new: int,
    historical: list[int],
    drift: float,
    max_angle_deg: float,
    min_similarity: float,
    radius: int,
    limit: int,
) -> list[tuple[int, float]]:
    """(keyframe id, similarity) of historical keyframes most similar to keyframe `new` by
    descriptor, best first, neighbour-suppressed, among those within reach of the drift:
    their estimated centre within drift x (path[new] - path[h]) m of new's, their optical
    axis within max_angle_deg of new's, similarity >= min_similarity. descriptors(ids) ->
    (len(ids), D) uint8 (collab.descriptors; asked only for `new` and the keyframes within
    reach, so they can be made on demand); G: (N, 4, 4) w2c; path: (N,) keyframe_path.
    Vectorised over the historical keyframes."""
    if not historical:
        return []
    h = np.asarray(historical, dtype=np.int64)
    g = G.detach().cpu().numpy()
    c = camera_centres(G)
    reach = drift * (path[new] - path[h])
    near = np.linalg.norm(c[h] - c[new], axis=1) <= reach
    axis = g[:, 2, :3]  # the optical axis in world: row 2 of R (w2c)
    near &= axis[h] @ axis[new] >= np.cos(np.deg2rad(max_angle_deg))
    h = h[near]
    if not len(h):
        return []
    d = descriptors(np.concatenate([[new], h]))
    sim = similarity_matrix(d[:1], d[1:])[0]
    keep = sim >= min_similarity
    scored = {int(k): float(s) for k, s in zip(h[keep], sim[keep], strict=True)}
    picked = suppress_neighbours([(-s, k) for k, s in scored.items()], radius, limit)
    return [(k, scored[k]) for k in picked]


def loop_correction(G_new_meas: torch.Tensor, G_new: torch.Tensor) -> tuple[float, float]:
    """(metres, degrees) between a measured and the current (4, 4) pose."""
    D = se3.log(G_new_meas @ se3.inv(G_new))
    return float(D[:3].norm()), float(D[3:].norm()) * 180.0 / torch.pi


def global_solve(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    cam: dba.Camera,
    edges: dba.Edges | None,
    odom_ii: torch.Tensor,
    odom_jj: torch.Tensor,
    loop_ii: torch.Tensor,
    loop_jj: torch.Tensor,
    loop_Z: torch.Tensor,
    z_prior: torch.Tensor | None,
    prior_valid: torch.Tensor | None,
    alpha: float,
    ba_iters: int,
    sigma_t: float = 0.01,
    sigma_r: float = 0.01,
    huber_px: float = 1.0,
    photo: dba.PhotoTerm | None = None,
    geo: dba.GeoTerm | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose graph over all keyframes, then `ba_iters` global DBA iterations.

    G: (N, 4, 4) w2c; odometry edges keep the current relative poses of
    (odom_ii, odom_jj); loop edges (loop_ii, loop_jj) carry measured relative
    poses loop_Z (L, 4, 4) = G_j G_i^-1. Keyframe 0 fixes the gauge. edges, z_prior,
    prior_valid: the BA's (None with ba_iters 0: the pose graph alone). photo: the
    photometric pose term of the BA (give it whenever tracking uses one: flow alone
    under-estimates motion, and a global BA without it pulls the poses back to that bias);
    geo: the depth term, likewise.
    """
    N = G.shape[0]
    Z_odom = G[odom_jj] @ se3.inv(G[odom_ii])
    ii = torch.cat([odom_ii, loop_ii])
    jj = torch.cat([odom_jj, loop_jj])
    Z = torch.cat([Z_odom, loop_Z])
    info = torch.diag(
        torch.tensor([1 / sigma_t**2] * 3 + [1 / sigma_r**2] * 3, dtype=G.dtype, device=G.device)
    ).expand(len(ii), 6, 6)
    fixed = torch.zeros(N, dtype=torch.bool, device=G.device)
    fixed[0] = True
    G = pose_graph_optimise(G, ii, jj, Z, info, fixed, iters=10)
    if ba_iters > 0:
        G, z, _ = dba.bundle_adjust(
            G,
            z,
            rays,
            cam,
            edges,
            z_prior,
            prior_valid,
            fixed,
            alpha,
            ba_iters,
            huber_px=huber_px,
            photo=photo,
            geo=geo,
        )
    return G, z
