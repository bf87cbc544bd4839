"""Scene boxes: a submap's axis-aligned box in world metres, normalised to [-1, 1]^3.

A box comes from config or from the first frame's back-projected depth plus
a margin, grown to at least `half_extent` around the camera. For unbounded
scenes a chain of boxes (submaps) is kept: observations outside every box
start a new box around them (`box_for_points`, continuing the box they leave,
`nearest_box`), cut back out of every existing box but a seam's overlap
(`clip_to_free`), so boxes tile space instead of stacking (each box a point lies
in is one more field evaluation), and queries blend the submaps with weights
that fall to zero at each box's faces (`blend_weights`), so there is no seam at
a boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcnd.errors import InputError
from mcnd.types import Intrinsics


@dataclass(frozen=True)
class Box:
    """Axis-aligned box [lo, hi] in world metres (float64 (3,) arrays)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def extent(self) -> np.ndarray:
        return self.hi - self.lo

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) world metres -> (N, 3), the box mapped onto [-1, 1]^3 per axis."""
        c = torch.as_tensor(self.centre, dtype=x.dtype, device=x.device)
        h = torch.as_tensor(self.extent / 2, dtype=x.dtype, device=x.device)
        return (x - c) / h

    def denormalize(self, xn: torch.Tensor) -> torch.Tensor:
        """(N, 3) in [-1, 1] -> world metres."""
        c = torch.as_tensor(self.centre, dtype=xn.dtype, device=xn.device)
        h = torch.as_tensor(self.extent / 2, dtype=xn.dtype, device=xn.device)
        return xn * h + c

    def depth_inside(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) world -> (N,) metres to the nearest face (negative outside)."""
        lo = torch.as_tensor(self.lo, dtype=x.dtype, device=x.device)
        hi = torch.as_tensor(self.hi, dtype=x.dtype, device=x.device)
        return torch.minimum(x - lo, hi - x).min(-1).values

    def contains(self, p: np.ndarray, shrink: float = 0.0) -> bool:
        """Whether world point p (3,) lies inside the box shrunk by `shrink` metres."""
        return bool(np.all(p >= self.lo + shrink) and np.all(p <= self.hi - shrink))

    def to_list(self) -> list[float]:
        return [float(v) for v in (*self.lo, *self.hi)]


def box_from_list(values: list[float], where: str = "field.bounds") -> Box:
    """[xmin, ymin, zmin, xmax, ymax, zmax] -> Box, checked."""
    if len(values) != 6:
        raise InputError(where, f"expected 6 numbers xmin,ymin,zmin,xmax,ymax,zmax, got {values}")
    lo, hi = np.array(values[:3], float), np.array(values[3:], float)
    if not np.all(hi > lo):
        raise InputError(where, f"max must exceed min on every axis, got {values}")
    return Box(lo, hi)


def backproject(depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, stride: int = 1):
    """Valid depth pixels (every `stride`) -> (M, 3) world points (float64)."""
    d = depth[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    m = d > 0
    z = d[m]
    x = (u[m] - intr.cx) / intr.fx * z
    y = (v[m] - intr.cy) / intr.fy * z
    pts = np.stack([x, y, z], -1)
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


def box_from_frame(
    depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, margin: float, half_extent: float
) -> Box:
    """Box around a frame: its depth points plus `margin`, grown to camera +- half_extent."""
    cam = c2w[:3, 3]
    lo, hi = cam - half_extent, cam + half_extent
    pts = backproject(depth, intr, c2w, stride=4)
    if len(pts):
        lo = np.minimum(lo, np.percentile(pts, 0.5, axis=0) - margin)
        hi = np.maximum(hi, np.percentile(pts, 99.5, axis=0) + margin)
    return Box(lo, hi)


def depths_inside(boxes: list[Box], x: torch.Tensor) -> torch.Tensor:
    """(N, 3) world -> (B, N): each box's depth_inside, all boxes in one pass (the same
    values: the same elementwise operations; in one pass, not B)."""
    lo = torch.as_tensor(np.stack([b.lo for b in boxes]), dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(np.stack([b.hi for b in boxes]), dtype=x.dtype, device=x.device)
    return torch.minimum(x[None] - lo[:, None], hi[:, None] - x[None]).min(-1).values


def segments_hit(
    boxes: list[Box],
    o: torch.Tensor,
    d: torch.Tensor,
    t0: torch.Tensor | float,
    t1: torch.Tensor | float,
) -> torch.Tensor:
    """Which ray segments meet any of the boxes (slab test).

    o, d: (R, 3) origins and directions; t0, t1: (R,) or scalars: the segment o + t d for
    t in [t0, t1]. Returns (R,) bool."""
    R = o.shape[0]
    t0 = torch.as_tensor(t0, dtype=o.dtype, device=o.device).expand(R)
    t1 = torch.as_tensor(t1, dtype=o.dtype, device=o.device).expand(R)
    tiny = torch.full_like(d, 1e-12)
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.where(d < 0, -tiny, tiny), d)
    hit = torch.zeros(R, dtype=torch.bool, device=o.device)
    for b in boxes:
        lo_t = torch.as_tensor(b.lo, dtype=o.dtype, device=o.device)
        hi_t = torch.as_tensor(b.hi, dtype=o.dtype, device=o.device)
        ta, tb = (lo_t - o) * inv, (hi_t - o) * inv
        enter = torch.maximum(torch.minimum(ta, tb).max(-1).values, t0)
        leave = torch.minimum(torch.maximum(ta, tb).min(-1).values, t1)
        hit |= enter <= leave
    return hit


def blend_weights(boxes: list[Box], x: torch.Tensor, ramp: float) -> torch.Tensor:
    """(N, 3) world points -> (B, N) non-negative weights, columns summing to 1 where a
    point lies inside some box (0 where it lies in none).

    Box k's raw weight is clamp(depth inside k / ramp, 0, 1): full in its interior,
    falling linearly to zero at its faces, so crossing from one box into an
    overlapping one is continuous however wide the overlap.
    """
    return blend_from_depths(depths_inside(boxes, x), ramp)


def blend_from_depths(depths: torch.Tensor, ramp: float) -> torch.Tensor:
    """blend_weights from the boxes' (B, N) depths_inside; boxes that hold none of the
    points (all depths < 0) may be left out: the others' weights stay the same."""
    w = (depths / max(ramp, 1e-6)).clamp(0, 1)
    inside = depths >= 0
    # a point exactly on a face of its only box still belongs to that box
    w = torch.where(inside & (w.sum(0, keepdim=True) == 0), torch.ones_like(w), w)
    return w / w.sum(0, keepdim=True).clamp(min=1e-12)


def uncovered(boxes: list[Box], pts: np.ndarray, shrink: float = 0.0) -> np.ndarray:
    """(M, 3) world points -> (M,) bool: inside no box (each shrunk by `shrink` metres)."""
    out = np.ones(len(pts), bool)
    for b in boxes:
        out &= ~np.all((pts >= b.lo + shrink) & (pts <= b.hi - shrink), axis=1)
    return out


def nearest_box(boxes: list[Box], pts: np.ndarray) -> int:
    """Index of the box the (M, 3) points `pts` lie nearest to (the largest median depth
    inside: points just beyond one of its faces), e.g. the box they are leaving."""
    d = depths_inside(boxes, torch.as_tensor(pts, dtype=torch.float64))  # (B, M)
    return int(torch.argmax(d.median(1).values))


def clip_to_free(
    box: Box,
    boxes: list[Box],
    pts: np.ndarray,
    overlap: float,
    min_extent: float = 0.0,
    hold: np.ndarray | None = None,
) -> Box:
    """`box` cut back out of the existing `boxes`, so that it reaches at most `overlap` into
    any of them (a seam to blend over) and its volume is mostly space no box covers.

    pts (M, 3): the observations the box is for (each outside every box). For each box it
    still lies deep inside (more than `overlap` on every axis; largest overlap first),
    one face moves to `overlap` inside that box's opposite face: the (axis, side) that
    keeps `hold` (3,) (the camera, where the box is for it too), then the most points,
    then the most volume; the face across is pushed out to `min_extent` (at least
    2 * overlap) from it if the cut left it thinner. Points cut off stay uncovered (a
    later keyframe starts a box for them)."""
    lo, hi = box.lo.copy(), box.hi.copy()
    keep = np.asarray(pts, np.float64)
    hold = None if hold is None else np.asarray(hold, np.float64)[None]
    thick = max(min_extent, 2 * overlap)
    for _ in range(2 * len(boxes) + 1):
        inter = [np.minimum(hi, b.hi) - np.maximum(lo, b.lo) for b in boxes]
        deep = [k for k, t in enumerate(inter) if np.all(t > overlap + 1e-9)]
        if not deep:
            break
        b = boxes[max(deep, key=lambda k: float(np.prod(inter[k])))]
        best = None
        for a in range(3):
            for up in (True, False):
                nlo, nhi = lo.copy(), hi.copy()
                if up:
                    nlo[a] = b.hi[a] - overlap
                    nhi[a] = max(nhi[a], nlo[a] + thick)
                else:
                    nhi[a] = b.lo[a] + overlap
                    nlo[a] = min(nlo[a], nhi[a] - thick)
                score = (
                    hold is None or bool(_inside(hold, nlo, nhi).all()),
                    int(_inside(keep, nlo, nhi).sum()),
                    float(np.prod(nhi - nlo)),
                )
                if best is None or score > best[0]:
                    best = (score, nlo, nhi)
        lo, hi = best[1], best[2]
        keep = keep[_inside(keep, lo, hi)]
    return Box(lo, hi)


def _inside(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(M, 3) points -> (M,) bool: inside [lo, hi]."""
    return np.all((p >= lo) & (p <= hi), axis=1)


def box_for_points(
    pts: np.ndarray,
    cam: np.ndarray,
    margin: float,
    overlap: float,
    max_extent: float,
    min_extent: float = 0.0,
    continues: Box | None = None,
) -> Box:
    """A new submap's box around observations `pts` (M, 3) that no box covers.

    The points' robust extent (0.5..99.5 percentiles) plus `margin` and `overlap`
    on every side (so the box reaches `overlap` into the neighbours it continues).
    Beside `continues` (the box they leave, `nearest_box`), the points lie beyond one of its
    faces (the axis they stick out of most): the new box reaches at least `overlap`
    back into it, grows to `min_extent` away from that face, and along the face it spans at least what `continues`
    spans, so one box holds the whole strip beyond the face (a wall just outside
    the first box is one more box, not one per view of it). At most `max_extent`
    metres an axis: a longer axis keeps the part nearest the camera `cam` (3,) that
    still holds the points (where they fit), and what is left starts another box later.
    """
    lo = np.percentile(pts, 0.5, axis=0) - margin - overlap
    hi = np.percentile(pts, 99.5, axis=0) + margin + overlap
    plo, phi = lo.copy(), hi.copy()  # what the new box must hold where it can
    short = np.maximum(0.0, min(min_extent, max_extent) - (hi - lo))
    if continues is not None:
        beyond_hi = np.maximum(0.0, pts - continues.hi).mean(0)
        beyond_lo = np.maximum(0.0, continues.lo - pts).mean(0)
        axis = int(np.argmax(np.maximum(beyond_hi, beyond_lo)))
        along = np.arange(3) != axis
        if beyond_hi[axis] >= beyond_lo[axis]:  # outward, and at least `overlap` back in
            hi[axis] += short[axis]
            lo[axis] = min(lo[axis], continues.hi[axis] - overlap)
        else:
            lo[axis] -= short[axis]
            hi[axis] = max(hi[axis], continues.lo[axis] + overlap)
        lo = np.where(along, np.minimum(lo, continues.lo), lo)
        hi = np.where(along, np.maximum(hi, continues.hi), hi)
    else:
        lo, hi = lo - short / 2, hi + short / 2
    ext = hi - lo
    long = ext > max_extent
    if np.any(long):
        # the window nearest the camera that still holds the points (where they fit)
        half = max_extent / 2
        fits = phi - plo <= max_extent
        c_lo = np.maximum(lo + half, np.where(fits, phi - half, -np.inf))
        c_hi = np.minimum(hi - half, np.where(fits, plo + half, np.inf))
        c = np.clip(cam, c_lo, np.maximum(c_lo, c_hi))
        lo = np.where(long, c - half, lo)
        hi = np.where(long, c + half, hi)
    # a box needs some thickness on every axis (a wall seen head-on is flat)
    grow = np.maximum(0.0, 4 * margin - (hi - lo)) / 2
    return Box(lo - grow, hi + grow)
