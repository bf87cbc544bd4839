"""A small textured room rendered by open3d raycasting, for tracking tests.

Independent of mcnd.data.synth so the tracking kernels can be tested on
geometry made here: an axis-aligned room with two boxes, coloured by a
smooth 3D procedural texture (sums of sinusoids), depth exact or with
mild noise.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from mcnd.types import Frame, Intrinsics


def _box(lo, hi, inward: bool) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*(np.subtract(hi, lo)))
    m.translate(lo)
    if inward:
        m.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles)[:, ::-1])
    return m


class Room:
    """Room [-2, 2] x [-1.5, 1.5] x [-1.25, 1.25] m with two boxes, procedurally textured."""

    def __init__(self, seed: int = 0):
        mesh = _box((-2, -1.5, -1.25), (2, 1.5, 1.25), inward=True)
        mesh += _box((0.6, 0.4, -1.25), (1.4, 1.5, -0.45), inward=False)
        mesh += _box((-1.5, -0.3, 0.5), (-0.9, 0.3, 1.25), inward=False)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        rng = np.random.default_rng(seed)
        self.freq = rng.normal(size=(3, 12, 3)) * rng.uniform(2, 25, size=(3, 12, 1))
        self.phase = rng.uniform(0, 2 * np.pi, size=(3, 12))

    def colour(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (..., 3) uint8 colours."""
        s = np.sin(np.einsum("...k,cfk->...cf", p, self.freq) + self.phase).mean(-1)
        return np.clip(127.5 + 300 * s, 0, 255).astype(np.uint8)

    def render(
        self, c2w: np.ndarray, intr: Intrinsics, index: int = 0, noise: float = 0.0, rng=None
    ) -> Frame:
        """RGB-D frame seen from camera-to-world pose c2w (OpenCV axes)."""
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
        dw = d @ c2w[:3, :3].T
        o = np.broadcast_to(c2w[:3, 3], dw.shape)
        rays = np.concatenate([o, dw], -1).astype(np.float32)
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth = t.astype(np.float64)  # ray direction has unit z, so t is depth
        p = o + dw * depth[..., None]
        rgb = self.colour(p)
        depth = depth.astype(np.float32)
        if noise > 0:
            rng = rng or np.random.default_rng(index)
            depth = depth + rng.normal(size=depth.shape).astype(np.float32) * noise * depth**2
        depth[~np.isfinite(depth)] = 0
        return Frame(index=index, timestamp=index / 30.0, rgb=rgb, depth=depth, pose=c2w.copy())


def look_at(eye, target, up=(0, -1, 0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at eye looking at target."""
    eye, target, up = (np.asarray(x, float) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def orbit(n: int, radius: float = 0.5, turns: float = 1.0) -> list[np.ndarray]:
    """n poses moving on a circle in the room centre, looking outward-ish (a loop when turns=1)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * turns * k / n
        eye = np.array([radius * np.cos(a), 0.1 * np.sin(2 * a), radius * np.sin(a)])
        tgt = eye + np.array([np.cos(a + 1.2), 0.2, np.sin(a + 1.2)])
        out.append(look_at(eye, tgt))
    return out


INTR = Intrinsics(width=320, height=240, fx=250.0, fy=250.0, cx=159.5, cy=119.5)
