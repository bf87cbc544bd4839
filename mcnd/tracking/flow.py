"""Dense optical flow (OpenCV DIS) with a forward-backward consistency confidence.

DIS takes the role of the learned flow network (RAFT weights cannot be
downloaded here). Flow is computed at `scale` of the input resolution and
returned in full-resolution pixels, sampled on the reduced DBA grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def to_gray(rgb: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (h, w) uint8 grey, resized by `scale` (area filter)."""
    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    if scale != 1.0:
        h, w = g.shape
        g = cv2.resize(g, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    return g


@dataclass
class GridFlow:
    """Flow from image i to image j on the DBA grid.

    target: (M, 2) float32 full-resolution pixel coordinates in j of the grid
    points of i; weight: (M,) float32 confidence in [0, 1] (0 = rejected);
    fb_err: (M,) float32 forward-backward error in full-resolution pixels.
    """

    target: np.ndarray
    weight: np.ndarray
    fb_err: np.ndarray

    def mean_flow(self, grid: np.ndarray) -> float:
        """Mean flow magnitude (full-res px) over confident points; inf when none."""
        ok = self.weight > 0
        if not ok.any():
            return float("inf")
        return float(np.linalg.norm(self.target[ok] - grid[ok], axis=1).mean())


@dataclass
class FlowImage:
    """A frame prepared for flow: small (h, w) uint8 grey at the flow
    resolution (DIS), full (H, W) uint8 grey at the input resolution (LK)."""

    small: np.ndarray
    full: np.ndarray


class DenseFlow:
    """DIS flow between grey images at a reduced resolution (`scale`), refined
    on the DBA grid by Lucas-Kanade at the full resolution."""

    def __init__(
        self,
        scale: float = 0.5,
        preset: str = "medium",
        fb_sigma_px: float = 1.0,
        lk_win: int = 11,
        lk_max_px: float = 1.0,
    ):
        if preset not in _PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}")
        self.scale = float(scale)
        self.fb_sigma_px = float(fb_sigma_px)
        self.lk_win = int(lk_win)
        self.lk_max_px = float(lk_max_px)
        self._dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
        self._dis.setUseSpatialPropagation(True)

    def prepare(self, rgb: np.ndarray) -> FlowImage:
        """(H, W, 3) uint8 RGB -> FlowImage."""
        full = to_gray(rgb)
        if self.scale == 1.0:
            return FlowImage(full, full)
        h, w = full.shape
        small = cv2.resize(
            full, (round(w * self.scale), round(h * self.scale)), interpolation=cv2.INTER_AREA
        )
        return FlowImage(small, full)

    def dense(self, gi: np.ndarray, gj: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(h, w) uint8 x2 -> (h, w, 2) float32 flow i -> j in reduced pixels.

        init: optional (h, w, 2) float32 initial flow (e.g. the rigid flow
        predicted by the current poses), which lets DIS follow large motions.
        """
        if init is None:
            return self._dis.calc(gi, gj, None)
        # DIS starts from the flow passed in when it has the image's size, CV_32FC2
        return self._dis.calc(gi, gj, np.array(init, dtype=np.float32, order="C"))

    def grid_flow(
        self,
        a: FlowImage,
        b: FlowImage,
        grid: np.ndarray,
        init_ab: np.ndarray | None = None,
        init_ba: np.ndarray | None = None,
    ) -> tuple[GridFlow, GridFlow]:
        """Flows a -> b and b -> a sampled on `grid` (M, 2) full-res pixel coordinates.

        Returns (flow_ab, flow_ba), each with its own forward-backward confidence
        w = exp(-(e / sigma)^2), zero where the target leaves the image. With
        lk_win > 0 the grid targets are refined by a single-level Lucas-Kanade
        step on the full-resolution images, started from the DIS flow (DIS's
        smoothing biases sub-pixel flow; LK on a small window is unbiased on
        textured points); points where LK moves more than lk_max_px from DIS,
        or fails, are rejected.
        """
        f_ab = self.dense(a.small, b.small, init_ab)
        f_ba = self.dense(b.small, a.small, init_ba)
        fa, fb = self._sample(f_ab, f_ba, grid), self._sample(f_ba, f_ab, grid)
        if self.lk_win > 0:
            fa, fb = self._refine(a.full, b.full, grid, fa), self._refine(b.full, a.full, grid, fb)
        return fa, fb

    def _refine(self, gi: np.ndarray, gj: np.ndarray, grid: np.ndarray, f: GridFlow) -> GridFlow:
        p0 = grid.astype(np.float32).reshape(-1, 1, 2)
        p1 = f.target.astype(np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-3)
        p1r, st, _ = cv2.calcOpticalFlowPyrLK(
            gi,
            gj,
            p0,
            p1.copy(),
            winSize=(self.lk_win, self.lk_win),
            maxLevel=0,
            criteria=crit,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        t = p1r.reshape(-1, 2)
        moved = np.linalg.norm(t - f.target, axis=1)
        ok = (st.reshape(-1) == 1) & (moved <= self.lk_max_px) & np.isfinite(t).all(1)
        target = np.where(ok[:, None], t, f.target).astype(np.float32)
        return GridFlow(target, (f.weight * ok).astype(np.float32), f.fb_err)

    def _sample(self, f_fw: np.ndarray, f_bw: np.ndarray, grid: np.ndarray) -> GridFlow:
        s = self.scale
        h, w = f_fw.shape[:2]
        # full-res pixel u -> reduced pixel (u + 0.5) * s - 0.5 (pixel-centre aware)
        g = (grid + 0.5) * s - 0.5
        fw = _bilinear(f_fw, g)  # reduced px
        p = g + fw
        bw = _bilinear(f_bw, p)
        err = np.linalg.norm(fw + bw, axis=1) / s
        inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
        weight = np.exp(-((err / self.fb_sigma_px) ** 2)) * inside
        target = grid + fw / s
        return GridFlow(
            target.astype(np.float32), weight.astype(np.float32), err.astype(np.float32)
        )


def _bilinear(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Sample (h, w, C) at (M, 2) float pixel coordinates (clamped) -> (M, C)."""
    h, w = img.shape[:2]
    x = np.clip(p[:, 0], 0, w - 1.001)
    y = np.clip(p[:, 1], 0, h - 1.001)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    ax = (x - x0)[:, None]
    ay = (y - y0)[:, None]
    a = img[y0, x0]
    b = img[y0, x0 + 1]
    c = img[y0 + 1, x0]
    d = img[y0 + 1, x0 + 1]
    return (a * (1 - ax) + b * ax) * (1 - ay) + (c * (1 - ax) + d * ax) * ay


def rigid_dense_flow(
    depth: np.ndarray, K: np.ndarray, Gji: np.ndarray, step: int = 4
) -> np.ndarray:
    """Dense flow predicted by a pose: (h, w) depth (m, 0 invalid) of image i at
    the flow resolution, its 3x3 K, (4, 4) G_j G_i^-1 -> (h, w, 2) float32 flow.

    Computed every `step` pixels and upsampled (it only initialises DIS);
    invalid pixels get the mean flow of the valid ones.
    """
    h, w = depth.shape
    d = depth[step // 2 :: step, step // 2 :: step].astype(np.float64)
    v, u = np.meshgrid(
        np.arange(step // 2, h, step, dtype=np.float64),
        np.arange(step // 2, w, step, dtype=np.float64),
        indexing="ij",
    )
    ok = d > 0
    d = np.where(ok, d, 1.0)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    Xj = X @ Gji[:3, :3].T + Gji[:3, 3]
    ok &= Xj[..., 2] > 1e-3
    Zj = np.where(ok, Xj[..., 2], 1.0)
    flow = np.stack(
        [K[0, 0] * Xj[..., 0] / Zj + K[0, 2] - u, K[1, 1] * Xj[..., 1] / Zj + K[1, 2] - v], -1
    )
    flow[~ok] = flow[ok].mean(0) if ok.any() else 0.0
    return cv2.resize(flow.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def photometric_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, H, W) float32 [grey, d/du, d/dv] (grey lightly smoothed,
    central differences) for the dense photometric term."""
    g = cv2.cvtColor(np.ascontiguousarray(rgb).astype(np.float32), cv2.COLOR_RGB2GRAY)
    g = cv2.GaussianBlur(g, (3, 3), 0.7)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    return np.stack([g, gx, gy])
