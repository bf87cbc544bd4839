"""Dense bundle adjustment over keyframe poses and per-pixel inverse depth.

Pure functions in torch (float64; CPU, or CUDA when the inputs live there):
`linearise` builds the Gauss-Newton normal equations, `solve` eliminates the
diagonal depth block with the Schur complement, `retract` applies the step.

Conventions. N keyframes with world-to-camera poses G (N, 4, 4); each
keyframe owns M grid points (full-resolution pixel coordinates, the same grid
for every keyframe) with inverse depth z (N, M). An edge e = (i, j) says: the
grid point m of keyframe i was seen by flow at target[e, m] in frame j. The
residual is r = target - pi(G_j G_i^-1 pi^-1(grid_m, z_im)) (pixels), weighted
by the flow confidence (a diagonal Mahalanobis weight) and a Huber factor;
the sensor depth adds alpha * (f * (z - z_sensor))^2 where the sensor is valid
(f = fx: inverse depth in "pixels per metre of baseline"). Poses are updated
on the left, G <- exp(xi) G, with twists (rho, phi) as in mcnd.geometry.se3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from mcnd.geometry import se3
from mcnd.tracking import native_ba

MIN_Z = 1e-2  # inverse depth bounds: 100 m .. 5 cm
MAX_Z = 20.0
CHUNK_POINTS = 1 << 18  # linearise's edge chunk, in grid points (~250 MB of temporaries)


@dataclass
class Camera:
    """Pinhole intrinsics as floats (full resolution)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def rays(self, grid: torch.Tensor) -> torch.Tensor:
        """(M, 2) pixel coordinates -> (M, 3) rays [x/z, y/z, 1]."""
        x = (grid[:, 0] - self.cx) / self.fx
        y = (grid[:, 1] - self.cy) / self.fy
        return torch.stack([x, y, torch.ones_like(x)], dim=-1)


@dataclass
class Edges:
    """E flow edges. ii, jj: (E,) long keyframe indices (source, target);
    target: (E, M, 2) pixel coordinates in j; weight: (E, M) confidence >= 0."""

    ii: torch.Tensor
    jj: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor

    def __len__(self) -> int:
        return int(self.ii.numel())


@dataclass
class Projection:
    """Reprojection of every edge. uv: (E, M, 2); valid: (E, M) bool;
    Jj: (E, M, 2, 6) d uv / d xi_j; Jz: (E, M, 2) d uv / d z_i (None when not asked
    for); Ad: (E, 6, 6) adjoint of G_j G_i^-1; Xj: (E, M, 3) the points in frame j.
    Ji = d uv / d xi_i = -Jj Ad (a property: the normal equations use Ad directly)."""

    uv: torch.Tensor
    valid: torch.Tensor
    Jj: torch.Tensor
    Jz: torch.Tensor | None
    Ad: torch.Tensor
    Xj: torch.Tensor

    @property
    def Ji(self) -> torch.Tensor:
        """(E, M, 2, 6) d uv / d xi_i."""
        E, M = self.uv.shape[:2]
        return -(self.Jj.reshape(E, 2 * M, 6) @ self.Ad).reshape(E, M, 2, 6)


@dataclass
class NormalEquations:
    """Gauss-Newton system over N poses (6 each) and N x M inverse depths.

    B: (6N, 6N) pose block; v: (6N,) pose gradient; C: (N, M) depth diagonal;
    w: (N, M) depth gradient; Eb: (nb, M, 6) pose-depth coupling blocks, block
    b couples pose block_pose[b] with the depths of keyframe block_src[b];
    cost: weighted squared error before the step (float).
    """

    B: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    w: torch.Tensor
    Eb: torch.Tensor
    block_pose: torch.Tensor
    block_src: torch.Tensor
    cost: float


def project(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    cam: Camera,
    ii: torch.Tensor,
    jj: torch.Tensor,
    depth_jacobian: bool = True,
) -> Projection:
    """Project the grid of keyframes ii into frames jj, with Jacobians.

    G: (N, 4, 4) world-to-camera; z: (N, M) inverse depth; rays: (M, 3);
    depth_jacobian=False leaves Jz out (None: motion-only and pose-only terms).
    """
    Gji = G[jj] @ se3.inv(G[ii])  # (E, 4, 4)
    zi = z[ii]  # (E, M)
    Rr = rays[None] @ Gji[:, :3, :3].transpose(-1, -2)  # (E, M, 3) = R ray
    Xj = Rr / zi[..., None] + Gji[:, None, :3, 3]
    X, Y, Z = Xj.unbind(-1)
    valid = (Z > 0.05) & (zi > 0)
    iz = 1.0 / torch.where(valid, Z, torch.ones_like(Z))
    x, y = X * iz, Y * iz
    fx, fy = cam.fx, cam.fy
    E, M = Z.shape
    uv = torch.empty(E, M, 2, dtype=Z.dtype, device=Z.device)
    torch.add(fx * x, cam.cx, out=uv[..., 0])
    torch.add(fy * y, cam.cy, out=uv[..., 1])
    # d uv / d xi_j for G_j <- exp(xi_j) G_j, twists (rho, phi), filled in place (no stacks)
    Jj = torch.empty(E, M, 2, 6, dtype=Z.dtype, device=Z.device)
    J0, J1 = Jj[:, :, 0], Jj[:, :, 1]
    J0[..., 1] = 0.0
    J1[..., 0] = 0.0
    fxx, fyx = -fx * x, fy * x  # the products in the order of the formulas below
    torch.mul(iz, fx, out=J0[..., 0])  # [fx iz, 0, -fx x iz, -fx x y, fx (1 + x^2), -fx y]
    torch.mul(fxx, iz, out=J0[..., 2])
    torch.mul(fxx, y, out=J0[..., 3])
    torch.mul(1 + x * x, fx, out=J0[..., 4])
    torch.mul(y, -fx, out=J0[..., 5])
    torch.mul(iz, fy, out=J1[..., 1])  # [0, fy iz, -fy y iz, -fy (1 + y^2), fy x y, fy x]
    torch.mul(-fy * y, iz, out=J1[..., 2])
    torch.mul(1 + y * y, -fy, out=J1[..., 3])
    torch.mul(fyx, y, out=J1[..., 4])
    J1[..., 5] = fyx
    # Xj = exp(-Ad(Gji) xi_i) Gji Xi  =>  d uv / d xi_i = -Jj Ad(Gji) (Projection.Ji)
    Ad = se3.adjoint(Gji)
    Jz = None
    if depth_jacobian:
        # d Xj / d z_i = -R ray / z^2
        s = -1.0 / (zi * zi)
        dX, dY, dZ = (Rr * s[..., None]).unbind(-1)
        Jz = torch.stack([fx * iz * (dX - x * dZ), fy * iz * (dY - y * dZ)], dim=-1)
    return Projection(uv, valid, Jj, Jz, Ad, Xj)


def residual_weights(
    r: torch.Tensor, weight: torch.Tensor, valid: torch.Tensor, huber_px: float
) -> torch.Tensor:
    """(E, M, 2) residual, (E, M) confidence, (E, M) valid -> (E, M) IRLS weight (Huber)."""
    n = (r[..., 0] * r[..., 0] + r[..., 1] * r[..., 1]).sqrt()
    return huber_weights(n, weight, valid, huber_px)


def huber_weights(
    a: torch.Tensor, weight: torch.Tensor | float, ok: torch.Tensor, delta: float
) -> torch.Tensor:
    """(...) residual magnitudes, confidence (broadcast), (...) valid -> (...) IRLS weight:
    weight * min(1, delta / a) where valid, else 0 (Huber's loss, threshold delta)."""
    hub = torch.where(a <= delta, torch.ones_like(a), delta / a.clamp(min=1e-12))
    return weight * hub * ok


def _assemble(
    B: torch.Tensor,
    v: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    Hjj: torch.Tensor,
    vj: torch.Tensor,
    Ad: torch.Tensor,
) -> None:
    """Add each edge's pose blocks to B (N, N, 6, 6) and gradient v (N, 6), in place, from
    Hjj = (W Jj)^T Jj (E, 6, 6) and vj = (W Jj)^T r (E, 6), with Ji = -Jj Ad (Ad: (E, 6, 6),
    `Projection.Ad`): Hij = (W Ji)^T Jj = -Ad^T Hjj, Hii = Ad^T Hjj Ad, vi = -Ad^T vj (6x6
    products instead of three more (6 x P) @ (P x 6) ones and the Ji of every point)."""
    AdT = Ad.transpose(-1, -2)
    Hij = -(AdT @ Hjj)
    Hii = -(Hij @ Ad)
    vi = -(AdT @ vj[..., None])[..., 0]
    B.index_put_((ii, ii), Hii, accumulate=True)
    B.index_put_((ii, jj), Hij, accumulate=True)
    B.index_put_((jj, ii), Hij.transpose(-1, -2), accumulate=True)
    B.index_put_((jj, jj), Hjj, accumulate=True)
    v.index_add_(0, ii, vi)
    v.index_add_(0, jj, vj)


def linearise(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    cam: Camera,
    edges: Edges,
    z_prior: torch.Tensor,
    prior_valid: torch.Tensor,
    alpha: float,
    huber_px: float = 2.0,
    with_depth: bool = True,
    chunk_points: int = CHUNK_POINTS,
) -> NormalEquations:
    """Normal equations of the flow-reprojection + depth-prior cost at (G, z).

    G: (N, 4, 4); z, z_prior: (N, M); prior_valid: (N, M) bool; rays (M, 3).
    with_depth=False builds the pose block only (C, w zero, no coupling blocks),
    for motion-only solves. The edges are projected and summed in chunks of about
    chunk_points grid points (E x M at once would be ~1 kB a point: 2.4 GB for a global BA
    of 1500 edges at 320x240); a window BA is one chunk.
    """
    N, M = z.shape
    dev, dt = G.device, G.dtype
    ii, jj = edges.ii, edges.jj
    E = len(edges)
    B = torch.zeros(N, N, 6, 6, dtype=dt, device=dev)
    v = torch.zeros(N, 6, dtype=dt, device=dev)
    Cz = torch.zeros(N, M, dtype=dt, device=dev)
    wz = torch.zeros(N, M, dtype=dt, device=dev)
    if with_depth:
        # pose-depth coupling: edge e touches depths of ii[e] from poses ii[e] and jj[e]
        keys = torch.cat([ii * N + ii, jj * N + ii])
        uniq, inv = torch.unique(keys, return_inverse=True)
        Eb = torch.zeros(uniq.numel(), M, 6, dtype=dt, device=dev)
    cost = 0.0
    step = max(1, chunk_points // max(M, 1))
    lib = native_ba.usable(G, z, rays, edges.target, edges.weight)
    for a in range(0, E, step):
        b = min(E, a + step)
        ic, jc = ii[a:b], jj[a:b]
        if lib is not None:  # the same sums from C, a pass a point (native_ba.c)
            Gji = G[jc] @ se3.inv(G[ic])
            Ad = se3.adjoint(Gji)
            Hjj, vj, c, Cze, wze, Ej = native_ba.flow(
                lib, Gji, z[ic], rays, edges.target[a:b], edges.weight[a:b], cam, huber_px,
                with_depth,
            )  # fmt: skip
            cost += float(c.sum())
            _assemble(B, v, ic, jc, Hjj, vj, Ad)
            if with_depth:
                Cz.index_add_(0, ic, Cze)
                wz.index_add_(0, ic, wze)
                Eb.index_add_(0, inv[a:b], -(Ej @ Ad))  # Ji = -Jj Ad
                Eb.index_add_(0, inv[E + a : E + b], Ej)
            continue
        P = project(G, z, rays, cam, ic, jc, depth_jacobian=with_depth)
        r = edges.target[a:b] - P.uv
        w = residual_weights(r, edges.weight[a:b], P.valid, huber_px)  # (e, M)
        r0, r1 = r[..., 0], r[..., 1]
        cost += float((w * (r0 * r0 + r1 * r1)).sum())
        e = b - a
        Jj2 = P.Jj.reshape(e, 2 * M, 6)
        WJjT = (P.Jj * w[..., None, None]).reshape(e, 2 * M, 6).transpose(1, 2)
        Hjj = WJjT @ Jj2  # (e, 6, 6)
        vj = (WJjT @ r.reshape(e, 2 * M, 1))[..., 0]  # (e, 6)
        _assemble(B, v, ic, jc, Hjj, vj, P.Ad)
        if not with_depth:
            continue
        del Jj2, WJjT
        Jz0, Jz1 = P.Jz[..., 0], P.Jz[..., 1]
        Cz.index_add_(0, ic, w * (Jz0 * Jz0 + Jz1 * Jz1))
        wz.index_add_(0, ic, w * (Jz0 * r0 + Jz1 * r1))
        wJz0, wJz1 = (w * Jz0)[..., None], (w * Jz1)[..., None]
        Ej = P.Jj[:, :, 0] * wJz0 + P.Jj[:, :, 1] * wJz1  # (e, M, 6)
        Ei = -(Ej @ P.Ad)  # Ji = -Jj Ad
        Eb.index_add_(0, inv[a:b], Ei)  # Ei's blocks (pose = source) never meet Ej's
        Eb.index_add_(0, inv[E + a : E + b], Ej)
    B = B.permute(0, 2, 1, 3).reshape(6 * N, 6 * N)
    v = v.reshape(-1)
    if not with_depth:
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return NormalEquations(
            B, v, Cz, wz, torch.zeros(0, M, 6, dtype=dt, device=dev), empty, empty, cost
        )
    # depth prior: diagonal block and gradient
    a_ = alpha * cam.fx * cam.fx * prior_valid.to(dt)
    Cz = Cz + a_
    wz = wz + a_ * (z_prior - z)
    cost += float((a_ * (z_prior - z) ** 2).sum())
    return NormalEquations(B, v, Cz, wz, Eb, uniq // N, uniq % N, cost)


def solve(
    eq: NormalEquations,
    fixed_poses: torch.Tensor,
    fixed_depths: bool = False,
    depth_damping: float = 1e-4,
    pose_damping: float = 1e-4,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One damped Gauss-Newton step -> (dxi (N, 6), dz (N, M)).

    fixed_poses: (N,) bool, poses held fixed (the gauge); fixed_depths: solve
    the poses only (motion-only). Depths are eliminated by the Schur
    complement S = B - E C^-1 E^T, rhs = v - E C^-1 w, then back-substituted
    dz = C^-1 (w - E^T dxi). Damping: C + depth_damping * C + 1e-9 and
    S + pose_damping * diag(S) + 1e-9.
    """
    N, M = eq.C.shape
    dev, dt = eq.B.device, eq.B.dtype
    S = eq.B.clone()
    rhs = eq.v.clone()
    Cinv = 1.0 / (eq.C * (1 + depth_damping) + 1e-9)
    free_block = ~fixed_poses[eq.block_pose]
    if not fixed_depths:
        Eb, bp, bs = eq.Eb[free_block], eq.block_pose[free_block], eq.block_src[free_block]
        F = Eb * Cinv[bs][..., None]  # (nb, M, 6) = E C^-1
        # rhs -= E C^-1 w
        rhs_b = (F.transpose(1, 2) @ eq.w[bs][..., None])[..., 0]  # (nb, 6)
        rhs6 = rhs.reshape(N, 6).clone()
        rhs6.index_add_(0, bp, -rhs_b)
        rhs = rhs6.reshape(-1)
        # S -= E C^-1 E^T: blocks sharing a source keyframe couple their poses;
        # one (6k x M) @ (M x 6k) product per source keyframe with k blocks
        S4 = S.reshape(N, 6, N, 6).permute(0, 2, 1, 3).contiguous()  # a copy
        lib = native_ba.usable(F, Eb, S4)
        if lib is not None:  # the same products, a pass a block pair (native_ba.c)
            native_ba.schur(lib, F, Eb, bs, bp, S4)
        for src in torch.unique(bs).tolist() if lib is None else []:
            idx = (bs == src).nonzero()[:, 0]
            k = idx.numel()
            Fm = F[idx].permute(1, 0, 2).reshape(M, 6 * k)
            Em = Eb[idx].permute(1, 0, 2).reshape(M, 6 * k)
            blk = (Fm.T @ Em).reshape(k, 6, k, 6).permute(0, 2, 1, 3)
            p = bp[idx]
            S4.index_put_((p[:, None].expand(k, k), p[None, :].expand(k, k)), -blk, accumulate=True)
        S = S4.permute(0, 2, 1, 3).reshape(6 * N, 6 * N)
    free = (~fixed_poses).repeat_interleave(6)
    dxi = torch.zeros(6 * N, dtype=dt, device=dev)
    if bool(free.any()):
        Sf = S[free][:, free]
        Sf = Sf + torch.diag(pose_damping * torch.diagonal(Sf) + 1e-9)
        L, info = torch.linalg.cholesky_ex(Sf)
        if int(info) == 0:
            dxi[free] = torch.cholesky_solve(rhs[free][:, None], L)[:, 0]
        else:
            dxi[free] = torch.linalg.lstsq(Sf, rhs[free][:, None]).solution[:, 0]
    dxi = dxi.reshape(N, 6)
    dz = torch.zeros_like(eq.C)
    if not fixed_depths:
        back = (eq.Eb @ dxi[eq.block_pose][..., None])[..., 0]  # (nb, M)
        t = eq.w.clone()
        t.index_add_(0, eq.block_src, -back)
        dz = Cinv * t
    return dxi, dz


def retract(
    G: torch.Tensor, z: torch.Tensor, dxi: torch.Tensor, dz: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a step: G <- exp(dxi) G (N, 4, 4), z <- clamp(z + dz) (N, M)."""
    return se3.exp(dxi) @ G, (z + dz).clamp(MIN_Z, MAX_Z)


def bundle_adjust(
    G: torch.Tensor,
    z: torch.Tensor,
    rays: torch.Tensor,
    cam: Camera,
    edges: Edges,
    z_prior: torch.Tensor,
    prior_valid: torch.Tensor,
    fixed_poses: torch.Tensor,
    alpha: float,
    iters: int,
    fixed_depths: bool = False,
    huber_px: float = 2.0,
    tol: float = 1e-6,
    photo: PhotoTerm | None = None,
    geo: GeoTerm | None = None,
    chunk_points: int = CHUNK_POINTS,
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Up to `iters` Gauss-Newton steps, stopping early once no pose moves more
    than `tol` (twist norm); returns (G, z, cost before the last step).
    photo, geo: optional photometric and depth terms added to the pose block. Shapes
    as in `linearise`; every term is summed over edge chunks of about chunk_points points."""
    cost = float("nan")
    geo_scale = None  # the depth term's weight factor (GeoTerm.sigma_ref_m)
    if native_ba.usable(G) is None:  # the torch code gathers from stacked planes: stack once
        photo = photo if photo is None else replace(photo, images=stacked(photo.images))
        geo = geo if geo is None else replace(geo, depth=stacked(geo.depth))
    for _ in range(iters):
        eq = linearise(
            G,
            z,
            rays,
            cam,
            edges,
            z_prior,
            prior_valid,
            alpha,
            huber_px,
            not fixed_depths,
            chunk_points,
        )
        tp, tg = pose_terms(G, cam, photo, geo, chunk_points)
        if tp is not None:
            eq.B, eq.v, eq.cost = eq.B + tp.B, eq.v + tp.v, eq.cost + tp.cost
        if tg is not None:
            if geo_scale is None:  # fixed at the first step: one cost for the whole solve
                geo_scale = noise_scale(robust_sigma(tg.mags), geo.sigma_ref_m)
            eq.B, eq.v = eq.B + geo_scale * tg.B, eq.v + geo_scale * tg.v
            eq.cost = eq.cost + geo_scale * tg.cost
        dxi, dz = solve(eq, fixed_poses, fixed_depths=fixed_depths)
        G, z = retract(G, z, dxi, dz)
        cost = eq.cost
        if float(dxi.norm(dim=-1).max()) < tol:
            break
    return G, z, cost


@dataclass
class PoseTermSums:
    """A pose-only term's Gauss-Newton pose block B (6N, 6N), gradient v (6N,) and cost,
    summed over edges; mags: the residual magnitudes (K,) the depth term used (its
    `robust_sigma`), None for the photometric term."""

    B: torch.Tensor
    v: torch.Tensor
    cost: float
    mags: torch.Tensor | None = None


def pose_terms(
    G: torch.Tensor,
    cam: Camera,
    photo: PhotoTerm | None,
    geo: GeoTerm | None,
    chunk_points: int = CHUNK_POINTS,
) -> tuple[PoseTermSums | None, PoseTermSums | None]:
    """The photometric and depth terms at G (N, 4, 4), each None when not given, summed over
    edge chunks of about chunk_points points (a global BA's projections of every edge at once
    held ~1 GB at 1500 edges at 320x240). A chunk's points are projected once for both terms
    when they are the same points (`_same_points`)."""
    if photo is not None and geo is not None and not _same_points(photo, geo):
        return pose_terms(G, cam, photo, None, chunk_points)[0], pose_terms(
            G, cam, None, geo, chunk_points
        )[1]
    term = photo if photo is not None else geo
    if term is None:
        return None, None
    N, E, n = G.shape[0], int(term.ii.numel()), int(term.rays.shape[0])

    def zero() -> PoseTermSums:
        B = torch.zeros(6 * N, 6 * N, dtype=G.dtype, device=G.device)
        return PoseTermSums(B, torch.zeros(6 * N, dtype=G.dtype, device=G.device), 0.0)

    out_p = zero() if photo is not None else None
    out_g = zero() if geo is not None else None
    mags = []
    z, rays = term.z.to(G.dtype), term.rays.to(G.dtype)
    step = max(1, chunk_points // max(n, 1))
    lib = native_ba.usable(G)
    for a in range(0, E, step):
        ii, jj = term.ii[a : a + step], term.jj[a : a + step]
        if lib is not None:  # the same sums from C, a pass a point (native_ba.c)
            Gji = G[jj] @ se3.inv(G[ii])
            Ad = se3.adjoint(Gji)
            for t, out in ((photo, out_p), (geo, out_g)):
                if t is None:
                    continue
                zt, rt = t.z.to(G.dtype)[ii], t.rays.to(G.dtype)
                if t is photo:
                    H, g, c = native_ba.photo(
                        lib, Gji, zt, rt, t.ref[ii], t.valid[ii], t.images, jj, t.height,
                        t.width, cam, t.weight, t.huber,
                    )  # fmt: skip
                else:
                    H, g, c, m = native_ba.geo(
                        lib, Gji, zt, rt, t.valid[ii], t.depth, jj, t.height, t.width, cam, t
                    )
                    mags.append(m)
                Bt = torch.zeros(N, N, 6, 6, dtype=G.dtype)
                vt = torch.zeros(N, 6, dtype=G.dtype)
                _assemble(Bt, vt, ii, jj, H, g, Ad)
                out.B += Bt.permute(0, 2, 1, 3).reshape(6 * N, 6 * N)
                out.v += vt.reshape(-1)
                out.cost += float(c.sum())
            continue
        P = project(G, z, rays, cam, ii, jj, depth_jacobian=False)
        if out_p is not None:
            B, v, c = photometric_normal_equations(G, cam, replace(photo, ii=ii, jj=jj), P)
            out_p.B += B
            out_p.v += v
            out_p.cost += c
        if out_g is not None:
            B, v, c, m = _geometric(G, cam, replace(geo, ii=ii, jj=jj), P)
            out_g.B += B
            out_g.v += v
            out_g.cost += c
            mags.append(m)
    if out_g is not None:
        out_g.mags = torch.cat(mags) if mags else z.new_zeros(0)
    return out_p, out_g


def dense_normal_matrix(eq: NormalEquations) -> tuple[torch.Tensor, torch.Tensor]:
    """The full (6N + NM) system [[B, E], [E^T, C]] and rhs [v, w] (for tests)."""
    N, M = eq.C.shape
    n = 6 * N + N * M
    H = torch.zeros(n, n, dtype=eq.B.dtype)
    H[: 6 * N, : 6 * N] = eq.B
    for b in range(eq.Eb.shape[0]):
        p, s = int(eq.block_pose[b]), int(eq.block_src[b])
        rows = slice(6 * p, 6 * p + 6)
        cols = 6 * N + s * M + torch.arange(M)
        H[rows, cols] += eq.Eb[b].T
        H[cols, rows] += eq.Eb[b]
    idx = 6 * N + torch.arange(N * M)
    H[idx, idx] = eq.C.reshape(-1)
    return H, torch.cat([eq.v, eq.w.reshape(-1)])


@dataclass
class PhotoTerm:
    """Dense photometric residuals that refine poses (depth fixed at the sensor's).

    For an edge (i, j): r = J_j(pi(G_j G_i^-1 X_i)) - I_i(p), over keyframe i's
    sample pixels p with sensor inverse depth. images: (3, N * H * W) float32
    [grey, d/du, d/dv] planes, frames stacked along the pixels (`sample_bilinear`), of
    frames H x W, or a list of the N frames' (3, H * W) planes (not stacked: the C kernels
    read each frame where it is; `stacked`);
    rays: (P, 3); z: (N, P) inverse depth (fixed); ref: (N, P) grey at the
    points; valid: (N, P) bool; ii, jj: (E,) edges; weight: scalar weight of
    a squared intensity residual relative to a squared flow pixel; huber: in
    grey levels. The term only adds to the pose block, so the Schur
    elimination of the flow depths is unchanged.
    """

    images: torch.Tensor | list[torch.Tensor]
    height: int
    width: int
    rays: torch.Tensor
    z: torch.Tensor
    ref: torch.Tensor
    valid: torch.Tensor
    ii: torch.Tensor
    jj: torch.Tensor
    weight: float
    huber: float = 10.0


def stacked(planes: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
    """(C, N * H * W) planes of N frames from a list of N frames' (C, H * W) (or as given)."""
    return planes if isinstance(planes, torch.Tensor) else torch.cat(list(planes), 1)


def sample_bilinear(
    flat: torch.Tensor,
    uv: torch.Tensor,
    jj: torch.Tensor,
    height: int,
    width: int,
    lowest: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Bilinear samples of stacked images by flat gathers (no per-edge copies).

    flat: (C, N * H * W) planes of N frames (channel-major: a gather of C contiguous rows
    is ~3x faster than one of (N * H * W, C) rows); uv: (E, P, 2) pixel positions in frame
    jj[e] (E,). Returns the samples (C, E, P) in flat's dtype, inside (E, P): at least a
    pixel from the border, and the smallest channel-0 value of the four neighbours (E, P;
    None with lowest=False)."""
    H, W = height, width
    flat = stacked(flat)
    x = uv[..., 0].clamp(0, W - 1.001)
    y = uv[..., 1].clamp(0, H - 1.001)
    x0, y0 = x.floor(), y.floor()
    ax, ay = (x - x0).to(flat.dtype), (y - y0).to(flat.dtype)
    E, P = x.shape
    base = (jj[:, None] * (H * W) + y0.long() * W + x0.long()).reshape(-1)  # (E P,)
    # index_select on the flat index: the values of flat[:, base] at a tenth of the time
    at = lambda b: flat.index_select(1, b).reshape(-1, E, P)  # noqa: E731
    a00, a01, a10, a11 = at(base), at(base + 1), at(base + W), at(base + W + 1)
    s = (a00 * (1 - ax) + a01 * ax) * (1 - ay) + (a10 * (1 - ax) + a11 * ax) * ay
    inside = (uv[..., 0] >= 1) & (uv[..., 0] <= W - 2) & (uv[..., 1] >= 1) & (uv[..., 1] <= H - 2)
    if not lowest:
        return s, inside, None
    low = torch.minimum(torch.minimum(a00[0], a01[0]), torch.minimum(a10[0], a11[0]))
    return s, inside, low


def pose_normal_equations(
    N: int,
    ii: torch.Tensor,
    jj: torch.Tensor,
    Ji: torch.Tensor | None,
    Jj: torch.Tensor,
    w: torch.Tensor,
    r: torch.Tensor,
    Ad: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton pose block (6N, 6N) and gradient (6N,) of per-point residuals.

    ii, jj: (E,) edges between N poses; Ji, Jj: (E, P, 6) d prediction / d xi of the two
    poses; w: (E, P) weights; r: (E, P) residuals target - prediction. Ad: (E, 6, 6) when
    Ji = -Jj Ad (a prediction that depends on the poses through G_j G_i^-1 only, as every
    term here: `Projection.Ad`); Ji is not read then (None)."""
    WJjT = (Jj * w[..., None]).transpose(1, 2)
    Hjj = WJjT @ Jj
    vj = (WJjT @ r[..., None])[..., 0]
    if Ad is not None:
        B = torch.zeros(N, N, 6, 6, dtype=Jj.dtype, device=Jj.device)
        v = torch.zeros(N, 6, dtype=Jj.dtype, device=Jj.device)
        _assemble(B, v, ii, jj, Hjj, vj, Ad)
        return B.permute(0, 2, 1, 3).reshape(6 * N, 6 * N), v.reshape(-1)
    WJiT = (Ji * w[..., None]).transpose(1, 2)
    Hij = WJiT @ Jj
    B = torch.zeros(N, N, 6, 6, dtype=Ji.dtype, device=Ji.device)
    B.index_put_((ii, ii), WJiT @ Ji, accumulate=True)
    B.index_put_((ii, jj), Hij, accumulate=True)
    B.index_put_((jj, ii), Hij.transpose(-1, -2), accumulate=True)
    B.index_put_((jj, jj), Hjj, accumulate=True)
    v = torch.zeros(N, 6, dtype=Ji.dtype, device=Ji.device)
    v.index_add_(0, ii, (WJiT @ r[..., None])[..., 0])
    v.index_add_(0, jj, vj)
    return B.permute(0, 2, 1, 3).reshape(6 * N, 6 * N), v.reshape(-1)


def photometric_normal_equations(
    G: torch.Tensor, cam: Camera, term: PhotoTerm, P: Projection | None = None
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Pose block (6N, 6N), gradient (6N,) and cost of the photometric term at G (N, 4, 4);
    P: the term's points already projected at G (`project`), if at hand."""
    N = G.shape[0]
    ii, jj = term.ii, term.jj
    if P is None:
        P = project(G, term.z.to(G.dtype), term.rays.to(G.dtype), cam, ii, jj, False)
    H, W = term.height, term.width
    uv = P.uv
    s, inside, _ = sample_bilinear(term.images, uv, jj, H, W, lowest=False)
    s = s.to(G.dtype)  # (3, E, P)
    r = term.ref[ii].to(G.dtype) - s[0]  # target - prediction (E, P)
    ok = P.valid & inside & term.valid[ii]
    w = huber_weights(r.abs(), term.weight, ok, term.huber)
    cost = float((w * r * r).sum())
    # d intensity / d xi = grad(u, v) . d uv / d xi
    gu, gv = s[1, :, :, None], s[2, :, :, None]  # (E, P, 1)
    Jj = gu * P.Jj[:, :, 0] + gv * P.Jj[:, :, 1]  # (E, P, 6); Ji = -Jj Ad
    B, v = pose_normal_equations(N, ii, jj, None, Jj, w, r, Ad=P.Ad)
    return B, v, cost


@dataclass
class GeoTerm:
    """Dense depth residuals that refine poses: frame i's points moved into frame j
    against frame j's sensor depth there (the geometric half of Open3D's hybrid odometry).

    For an edge (i, j): r = Z_j(X) - D_j(pi(X)), X = G_j G_i^-1 pi^-1(p, z_i), over frame
    i's sample pixels p. depth: (3, N * H * W) float32 [depth m, d/du, d/dv] planes of each
    frame (`depth_gradient_image`), stacked along the pixels, or a list of the N frames'
    (3, H * W) (as PhotoTerm.images); rays: (P, 3); z: (N, P)
    inverse depth (fixed); valid: (N, P); ii, jj: (E,); weight: of a squared metre relative
    to a squared flow pixel; huber_m: Huber threshold; residuals beyond max_m (occlusion)
    and pixels whose depth changes by more than max_grad m a pixel (edges) are left out.
    sigma_ref_m > 0: `weight` is meant for depth residuals of that robust sigma, and
    `bundle_adjust` scales it by (sigma_ref_m / sigma)^2 (`noise_scale`), sigma the
    residuals' at its first step: a noisier sensor's depth weighs less against the flow."""

    depth: torch.Tensor | list[torch.Tensor]
    height: int
    width: int
    rays: torch.Tensor
    z: torch.Tensor
    valid: torch.Tensor
    ii: torch.Tensor
    jj: torch.Tensor
    weight: float
    huber_m: float = 0.02
    max_m: float = 0.1
    max_grad: float = 0.05
    sigma_ref_m: float = 0.0


def depth_gradient_image(depth) -> torch.Tensor:
    """(H, W) depth (m, 0 invalid) -> (3, H * W) float32 [depth, d/du, d/dv] planes (central
    differences); pixels without a full valid 3x3 neighbourhood read as 0 (invalid)."""
    d = torch.as_tensor(depth, dtype=torch.float32)
    d = torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)
    H, W = d.shape
    p = torch.nn.functional.pad(d[None, None], (1, 1, 1, 1))[0, 0]
    du = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    dv = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    ok = torch.ones_like(d, dtype=torch.bool)
    for dy in range(3):
        for dx in range(3):
            ok &= p[dy : dy + H, dx : dx + W] > 0
    return torch.stack([torch.where(ok, d, 0.0), du * ok, dv * ok]).reshape(3, H * W)


def _same_points(photo: PhotoTerm, geo: GeoTerm) -> bool:
    """Whether the two terms project the same points along the same edges."""
    return (
        photo.rays is geo.rays
        and torch.equal(photo.ii, geo.ii)
        and torch.equal(photo.jj, geo.jj)
        and torch.equal(photo.z, geo.z)
    )


def noise_scale(sigma: float, sigma_ref: float, max_scale: float = 10.0) -> float:
    """Weight factor (sigma_ref / sigma)^2 of a term whose weight was set for residuals of
    robust sigma sigma_ref, within [1 / max_scale, max_scale]; 1 when sigma_ref <= 0 (a
    fixed weight) or sigma is not a positive number (no residuals)."""
    if sigma_ref <= 0 or not math.isfinite(sigma) or sigma <= 0:
        return 1.0
    return float(min(max((sigma_ref / sigma) ** 2, 1.0 / max_scale), max_scale))


def geometric_normal_equations(
    G: torch.Tensor, cam: Camera, term: GeoTerm, P: Projection | None = None
) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """Pose block (6N, 6N), gradient (6N,), cost and the residuals' robust sigma (m:
    1.4826 x their median magnitude; nan without residuals) of the depth term at G
    (N, 4, 4); P: the term's points already projected at G (`project`), if at hand."""
    B, v, cost, a = _geometric(G, cam, term, P)
    return B, v, cost, robust_sigma(a)


def robust_sigma(a: torch.Tensor) -> float:
    """1.4826 x the median of residual magnitudes a (K,); nan when K = 0."""
    return 1.4826 * float(a.median()) if a.numel() else float("nan")


def _geometric(
    G: torch.Tensor, cam: Camera, term: GeoTerm, P: Projection | None = None
) -> tuple[torch.Tensor, torch.Tensor, float, torch.Tensor]:
    """`geometric_normal_equations` with the residual magnitudes (K,) of the points used in
    place of their sigma."""
    N = G.shape[0]
    ii, jj = term.ii, term.jj
    z = term.z.to(G.dtype)
    rays = term.rays.to(G.dtype)
    if P is None:
        P = project(G, z, rays, cam, ii, jj, depth_jacobian=False)
    X, Y, Zc = P.Xj.unbind(-1)
    H, W = term.height, term.width
    s, inside, lowest = sample_bilinear(term.depth, uv=P.uv, jj=jj, height=H, width=W)
    s = s.to(G.dtype)
    corners = lowest > 0  # all four neighbours have depth
    gu, gv = s[1], s[2]
    r = Zc - s[0]  # target 0 - prediction (D(uv) - Z), as in the other terms
    ok = P.valid & inside & corners & term.valid[ii] & (r.abs() < term.max_m)
    ok &= (gu.abs() < term.max_grad) & (gv.abs() < term.max_grad)
    w = huber_weights(r.abs(), term.weight, ok, term.huber_m)
    cost = float((w * r * r).sum())
    # d prediction / d xi_j = grad D . d uv / d xi_j - d Z / d xi_j, d Z / d xi_j = [0 0 1 Y -X 0]
    Jj = gu[..., None] * P.Jj[:, :, 0] + gv[..., None] * P.Jj[:, :, 1]
    Jj[..., 2] -= 1.0  # - d Z / d xi_j, only its nonzero entries
    Jj[..., 3] -= Y
    Jj[..., 4] += X
    # Ji = grad D . d uv / d xi_i - d Z / d xi_i = -Jj Ad (both halves carry -Ad)
    B, v = pose_normal_equations(N, ii, jj, None, Jj, w, r, Ad=P.Ad)
    return B, v, cost, r.abs()[ok]
