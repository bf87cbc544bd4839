"""SE(3) in torch: exp, log, inverse, compose, point transforms.

Twists are (..., 6) = (rho, phi): translation part first, rotation part
second. Poses are (..., 4, 4) homogeneous matrices. Small-angle branches use
Taylor series so gradients stay finite at the identity.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-6


def hat(phi: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix [phi]_x."""
    x, y, z = phi.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*phi.shape[:-1], 3, 3)


def vee(W: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) skew matrix -> (..., 3)."""
    return torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], dim=-1)


def _coeffs(theta2: torch.Tensor):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, safely."""
    small = theta2 < _EPS
    t2s = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2s)
    A = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(t) / t)
    B = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(t)) / t2s)
    C = torch.where(
        small, 1.0 / 6 - theta2 / 120 + theta2**2 / 5040, (t - torch.sin(t)) / (t2s * t)
    )
    return A, B, C


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues)."""
    theta2 = (phi * phi).sum(-1)
    A, B, _ = _coeffs(theta2)
    W = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(W)
    return eye + A[..., None, None] * W + B[..., None, None] * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) axis-angle, angle in [0, pi]."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((tr - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    theta = torch.acos(cos)
    w = vee(R - R.transpose(-1, -2)) / 2  # sin(theta) * axis
    sin = torch.sin(theta)
    small = theta < 1e-4
    scale = torch.where(
        small, 1 + theta**2 / 6, theta / torch.where(small, torch.ones_like(sin), sin)
    )
    phi = scale[..., None] * w
    # Near pi, sin(theta) -> 0 and w loses the axis: take it from R + I instead.
    near_pi = theta > np.pi - 1e-3
    if bool(near_pi.any()):
        S = (R + torch.eye(3, dtype=R.dtype, device=R.device)) / 2
        diag = torch.diagonal(S, dim1=-2, dim2=-1).clamp(min=0)
        k = diag.argmax(-1, keepdim=True)
        col = torch.gather(S, -1, k[..., None, :].expand(*S.shape[:-1], 1)).squeeze(-1)
        axis = col / col.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        sign = torch.sign((axis * w).sum(-1, keepdim=True))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        theta_pi = torch.atan2(w.norm(dim=-1), (tr - 1) / 2)  # acos loses digits near pi
        phi = torch.where(near_pi[..., None], axis * sign * theta_pi[..., None], phi)
    return phi


def exp(xi: torch.Tensor) -> torch.Tensor:
    """(..., 6) twist (rho, phi) -> (..., 4, 4) pose."""
    rho, phi = xi[..., :3], xi[..., 3:]
    theta2 = (phi * phi).sum(-1)
    A, B, C = _coeffs(theta2)
    W = hat(phi)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(W)
    R = eye + A[..., None, None] * W + B[..., None, None] * W2
    V = eye + B[..., None, None] * W + C[..., None, None] * W2
    t = (V @ rho[..., None])[..., 0]
    T = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def log(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) pose -> (..., 6) twist (rho, phi)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    phi = so3_log(R)
    theta2 = (phi * phi).sum(-1)
    A, B, _ = _coeffs(theta2)
    small = theta2 < _EPS
    t2s = torch.where(small, torch.ones_like(theta2), theta2)
    # V^-1 = I - W/2 + (1 - A / (2B)) / theta^2 W^2
    D = torch.where(small, 1.0 / 12 + theta2 / 720, (1 - A / (2 * B)) / t2s)
    W = hat(phi)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand_as(W)
    Vinv = eye - 0.5 * W + D[..., None, None] * (W @ W)
    rho = (Vinv @ t[..., None])[..., 0]
    return torch.cat([rho, phi], dim=-1)


def inv(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) -> inverse pose, using R^T."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1
    return out


def transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply (..., 4, 4) poses to (..., N, 3) points -> (..., N, 3)."""
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def adjoint(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) -> (..., 6, 6) adjoint for (rho, phi) twists: Ad_T xi = log(T exp(xi) T^-1)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = torch.zeros(*T.shape[:-2], 6, 6, dtype=T.dtype, device=T.device)
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., :3, 3:] = hat(t) @ R
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a 3x3 rotation matrix, degrees (numpy helper for metrics and tests)."""
    c = (np.trace(R[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def exp_np(xi: np.ndarray) -> np.ndarray:
    """numpy (6,) or (N, 6) twist -> (4, 4) or (N, 4, 4) pose, float64."""
    return exp(torch.as_tensor(np.asarray(xi, dtype=np.float64))).numpy()


def log_np(T: np.ndarray) -> np.ndarray:
    """numpy (4, 4) or (N, 4, 4) pose -> twist, float64."""
    return log(torch.as_tensor(np.asarray(T, dtype=np.float64))).numpy()
