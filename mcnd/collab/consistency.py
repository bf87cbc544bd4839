"""Registration refinement by the consistency loss (the paper's L_lc + L_ld).

Once a geometric check accepted an edge and the peer's weights arrived, the
own field a and the peer's field b (queried through T_ab, b's frame -> a's)
are compared along rays of the own keyframes that the edge matched, and at
points near those rays' sensor depth; T_ab is refined by Gauss-Newton with
Levenberg-Marquardt damping on a twist, each residual Huber-weighted (IRLS):

    r_depth = (d_b - d_a) / depth_scale_m        one per ray (volume-rendered depth)
    r_rgb   = (c_b - c_a) / rgb_scale            three per ray (rendered colour)

Both fields are rendered by the same renderer (its beta), with samples only
within +-render_band_m of the sensor depth and the result normalised by the
accumulated weight: over a whole ray, the free-space density of an SDF
renderer whose beta is not yet small (sigmoid(-trunc / beta) / beta, about
0.3 / m at beta 2 cm) ends most rays long before the surface, and the
rendered depth says little about where the surface is.
    r_sdf   = (s_b - s_a) * trunc / sdf_scale_m  one per point (SDF, metres)

    L = sum_k w_k mean_i huber(r_ki)             (k: depth, rgb, sdf)

The own side is a fixed target (rendered once); only b moves. The rays and
points are chosen once at the start (own render near the sensor depth, the
peer's render sees a surface) and kept, so the loss before and after compare.

Jacobians without a (N, 6) autograd Jacobian: every residual depends on the
twist only through its own samples p (peer frame), so one backward pass of
sum(r) per residual kind gives dr/dp per sample; with p' = exp(xi) p,
dp'/dxi = [I, -[p]x] at xi = 0, i.e. J = [g, p x g], summed over a ray's
samples. Twists are (rho, phi) as in mcnd.geometry.se3.

The refined T is accepted only when the robust loss dropped by `min_gain`
(relative) and the correction from the start is within max_delta_m /
max_delta_deg; otherwise the start (RANSAC / ICP) is kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from mcnd.collab.align import rigid_error
from mcnd.geometry import se3

Query = Callable[..., object]  # (x (N, 3), with_color=True, color_mask=None) -> FieldOutput


@dataclass
class RefineParams:
    """iters: LM iterations (each one forward + a few backward passes); render_samples:
    samples a ray within +-render_band_m of the sensor depth; sdf_per_ray:
    points per ray within +-band_m of the sensor depth; scales turn residuals into
    units of about one expected error; huber: kernel threshold in those units;
    w_*: weights of the three terms; min_acc: rendered opacity for a ray to count;
    prior_*: a Gaussian prior at the start (0.5 |delta / prior|^2 added to L while
    solving; loss_before / loss_after are L without it);
    gate_m: own render within this of the sensor depth; max_step_*: trust region of
    one step; max_delta_*: the largest accepted correction; min_gain: the relative
    loss drop needed; min_rays: fewer usable rays and nothing is tried."""

    iters: int = 12
    render_samples: int = 16
    render_band_m: float = 0.06
    sdf_per_ray: int = 4
    band_m: float = 0.03
    depth_scale_m: float = 0.01
    rgb_scale: float = 0.05
    sdf_scale_m: float = 0.01
    huber: float = 1.5
    w_depth: float = 1.0
    w_rgb: float = 0.5
    w_sdf: float = 1.0
    min_acc: float = 0.5
    gate_m: float = 0.05
    max_step_m: float = 0.02
    max_step_deg: float = 1.0
    prior_m: float = 0.25
    prior_deg: float = 10.0
    max_delta_m: float = 0.05
    max_delta_deg: float = 2.0
    min_gain: float = 0.05
    min_rays: int = 32


@dataclass
class RefineResult:
    """T_ab (4, 4): the refined transform when accepted, else the start; T_solved: what
    the solve reached either way; loss_*: L at the start and at T_solved; delta_*: the
    correction T_solved vs the start; rays, points: residuals used; reason: why it was
    not accepted ('' when it was)."""

    T_ab: np.ndarray
    T_solved: np.ndarray
    loss_before: float
    loss_after: float
    iters: int
    accepted: bool
    delta_m: float
    delta_deg: float
    rays: int
    points: int
    seconds: float
    reason: str = ""

    def to_json(self) -> dict:
        return {
            "refined": self.accepted,
            "delta_cm": round(self.delta_m * 100, 3),
            "delta_deg": round(self.delta_deg, 4),
            "loss_before": round(self.loss_before, 6),
            "loss_after": round(self.loss_after, 6),
            "iters": self.iters,
            "rays": self.rays,
            "points": self.points,
            "seconds": round(self.seconds, 3),
            "reason": self.reason,
        }


def _huber(r: torch.Tensor, k: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber cost and IRLS weight of scaled residuals r (any shape)."""
    a = r.abs()
    cost = torch.where(a <= k, 0.5 * r * r, k * (a - 0.5 * k))
    w = torch.where(a <= k, torch.ones_like(a), k / a.clamp(min=1e-12))
    return cost, w


def _jac(g: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """dr/dp (..., 3) at peer-frame points p (..., 3) -> dr/dxi (..., 6), xi = (rho, phi)."""
    return torch.cat([g, torch.cross(p, g, dim=-1)], -1)


def refine_registration(
    own: Query,
    peer: Query,
    T_ab: np.ndarray,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    depth: torch.Tensor,
    renderer,
    truncation_m: float,
    params: RefineParams | None = None,
) -> RefineResult:
    """Refine T_ab (4, 4), the peer's (b) frame -> the own (a) frame, on own keyframe rays.

    own, peer: field queries in their own frames (sdf in truncation units, rgb);
    origins, dirs (R, 3) own-frame rays (dirs with camera z = 1, as pixel_rays);
    depth (R,) their sensor depth (0 = invalid); renderer: mcnd.render.Renderer
    (rendered without perturbation). Pure: reads the fields, changes nothing."""
    p = params or RefineParams()
    t0 = time.perf_counter()
    T0 = np.asarray(T_ab, np.float64)
    dt = origins.dtype
    o, d, dep = origins.detach(), dirs.detach(), depth.detach()
    keep = dep > 0
    o, d, dep = o[keep], d[keep], dep[keep]
    n_s = max(int(p.sdf_per_ray), 0)
    offs = torch.linspace(-p.band_m, p.band_m, n_s, dtype=dt) if n_s > 1 else torch.zeros(n_s)
    xs = o[:, None, :] + (dep[:, None] + offs.to(dt)[None, :])[..., None] * d[:, None, :]

    def fail(reason: str, rays: int = 0) -> RefineResult:
        return RefineResult(
            T0, T0, float("nan"), float("nan"), 0, False, 0.0, 0.0, rays, 0,
            time.perf_counter() - t0, reason,
        )  # fmt: skip

    if len(o) < p.min_rays:
        return fail("too_few_rays", len(o))
    from mcnd.render.renderer import Renderer

    band = Renderer(
        0, p.render_samples, p.render_band_m, renderer.near, renderer.far,
        renderer.truncation, float(renderer.beta.detach()), renderer.beta_min,
    ).requires_grad_(False)  # fmt: skip

    def render(q):
        """Depth (R,), colour (R, 3) normalised by the accumulated weight, and it (R,)."""
        rb = band.render(q, o, d, dep, perturb=False)
        acc = rb.out.acc.clamp(min=1e-6)
        return rb.out.depth / acc, rb.out.rgb / acc[:, None], rb.out.acc

    with torch.no_grad():
        d_a, c_a, acc_a = render(own)
        s_a = own(xs.reshape(-1, 3), with_color=False).sdf.view(len(o), n_s)
    ray_ok = (acc_a >= p.min_acc) & ((d_a - dep).abs() <= p.gate_m)

    def evaluate(M: np.ndarray, mask: torch.Tensor | None, jac: bool):
        """M (4, 4): own frame -> peer frame. Returns (L, H (6, 6), b (6,), rb, sb)."""
        Mt = torch.as_tensor(M, dtype=dt)
        R, t = Mt[:3, :3], Mt[:3, 3]
        rec: dict[str, torch.Tensor] = {}

        def q(x, with_color=True, color_mask=None):
            y = (x @ R.T + t).detach().requires_grad_(jac)
            rec["p"] = y
            return peer(y, with_color=with_color, color_mask=color_mask)

        with torch.set_grad_enabled(jac):
            rb = render(q)
            p_r = rec["p"]
            p_s = (xs.reshape(-1, 3) @ R.T + t).detach().requires_grad_(jac)
            sb = peer(p_s, with_color=False).sdf.view(len(o), n_s)
        if mask is None:
            return None, None, None, rb, sb
        m_r, m_s = mask
        terms = []
        if m_r.any():
            terms.append((p.w_depth, (rb[0] - d_a)[m_r] / p.depth_scale_m, p_r, "ray"))
            for ch in range(3):
                r = (rb[1][:, ch] - c_a[:, ch])[m_r] / p.rgb_scale
                terms.append((p.w_rgb / 3, r, p_r, "ray"))
        if m_s.any():
            terms.append((p.w_sdf, (sb - s_a)[m_s] * truncation_m / p.sdf_scale_m, p_s, "pt"))
        L = 0.0
        H = torch.zeros(6, 6, dtype=torch.float64)
        b = torch.zeros(6, dtype=torch.float64)
        for i, (wk, r, pts, kind) in enumerate(terms):
            cost, w = _huber(r.detach(), p.huber)
            scale = wk / max(len(r), 1)
            L += float(cost.sum()) * scale
            if not jac or wk == 0:
                continue
            (g,) = torch.autograd.grad(r.sum(), pts, retain_graph=i < len(terms) - 1)
            J = _jac(g, pts.detach())
            if kind == "ray":
                J = J.view(len(o), -1, 6).sum(1)[m_r]
            else:
                J = J.view(len(o), n_s, 6)[m_s]
            J, rr, ww = J.double(), r.detach().double(), w.double()
            H += scale * (J * ww[:, None]).T @ J
            b += scale * (J * (ww * rr)[:, None]).sum(0)
        return L, H, b, rb, sb

    M0 = np.linalg.inv(T0)
    _, _, _, rb0, sb0 = evaluate(M0, None, jac=False)
    m_r = ray_ok & (rb0[2] >= p.min_acc)
    m_s = m_r[:, None] & (s_a.abs() < 0.999) & (sb0.abs() < 0.999)
    if int(m_r.sum()) < p.min_rays:
        return fail("too_few_rays", int(m_r.sum()))
    mask = (m_r, m_s)
    # a weak prior at the start (prior_m, prior_deg): directions the fields do not
    # constrain (a floor alone leaves three) stay where the check put them
    Wp = torch.tensor([1 / p.prior_m] * 3 + [1 / np.radians(p.prior_deg)] * 3, dtype=torch.float64)
    M0t = torch.as_tensor(M0, dtype=torch.float64)

    def with_prior(M, L, H, b):
        delta = se3.log(torch.as_tensor(M, dtype=torch.float64) @ se3.inv(M0t))
        r = Wp * delta
        return L + 0.5 * float(r @ r), H + torch.diag(Wp * Wp), b + Wp * r

    L0, H, b, _, _ = evaluate(M0, mask, jac=True)
    M, L, lam, iters = M0, L0, 1e-3, 0
    F, H, b = with_prior(M0, L0, H, b)
    max_rho, max_phi = p.max_step_m, np.radians(p.max_step_deg)
    for _ in range(p.iters):
        iters += 1
        A = H + lam * torch.diag(torch.diagonal(H)) + 1e-9 * torch.eye(6, dtype=H.dtype)
        xi = -torch.linalg.solve(A, b)
        s = min(1.0, max_rho / max(float(xi[:3].norm()), 1e-12))
        s = min(s, max_phi / max(float(xi[3:].norm()), 1e-12))
        xi = xi * s
        M_new = se3.exp(xi).numpy() @ M
        L_new, H_new, b_new, _, _ = evaluate(M_new, mask, jac=True)
        F_new, H_new, b_new = with_prior(M_new, L_new, H_new, b_new)
        if np.isfinite(F_new) and F_new < F:
            M, L, F, H, b = M_new, L_new, F_new, H_new, b_new
            lam = max(lam / 3, 1e-6)
            if float(xi.norm()) < 1e-6:
                break
        else:
            lam *= 8
            if lam > 1e4:
                break
    T_new = np.linalg.inv(M)
    dm, ddeg = rigid_error(T_new, T0)
    reason = ""
    if not (np.isfinite(L) and np.isfinite(T_new).all()):
        reason = "not_finite"
    elif L > L0 * (1 - p.min_gain):
        reason = "no_gain"
    elif dm > p.max_delta_m or ddeg > p.max_delta_deg:
        reason = "correction_too_large"
    ok = reason == ""
    return RefineResult(
        T_new if ok else T0, T_new, float(L0), float(L), iters, ok, dm, ddeg,
        int(m_r.sum()), int(m_s.sum()), time.perf_counter() - t0, reason,
    )  # fmt: skip


def keyframe_rays(
    store, slots: list[int], n: int, gen: torch.Generator, K: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n pixels drawn over the given slots of a KeyframeStore, as own-frame rays at the
    slots' current poses: origins (n, 3), dirs (n, 3), sensor depth (n,)."""
    from mcnd.render.rays import pixel_rays

    smp = store.sample(n, slots, gen)
    T = store.poses_tensor()[smp.slot]
    o, d = pixel_rays(smp.uv, torch.as_tensor(K, dtype=torch.float32, device=T.device), T)
    return o, d, smp.depth
