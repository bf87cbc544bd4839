"""Typed values shared across mcnd (not string-keyed dicts)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: pixel (u, v) is the ray K^-1 [u, v, 1] (dataset convention)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera resized to width x height (pixel-centre aware)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )


@dataclass
class Frame:
    """One RGB-D frame.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 metres, 0 = invalid;
    pose: (4, 4) float64 camera-to-world in OpenCV axes (x right, y down, z
    forward) or None when the sequence has no ground truth for this frame.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray | None = None


@dataclass
class TrackResult:
    """What a pose source (the tracker, or GT poses) says about one frame.

    pose: (4, 4) camera-to-world estimate of this frame; keyframe_id: the id
    of the keyframe this frame became, or None; updated_keyframes: keyframe
    id -> refined (4, 4) camera-to-world pose, for keyframes whose pose
    changed in this step (window BA, loop closure); loop_closed: a loop
    closure ran in this step.
    """

    pose: np.ndarray
    keyframe_id: int | None = None
    updated_keyframes: dict[int, np.ndarray] | None = None
    loop_closed: bool = False

    @property
    def is_keyframe(self) -> bool:
        return self.keyframe_id is not None


class PoseSource(Protocol):
    """Gives every frame a pose and decides keyframes: the tracker, or GT poses."""

    def track(self, frame: Frame) -> TrackResult: ...

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses of every frame so far, re-anchored to keyframes."""
        ...

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Keyframe id -> current (4, 4) camera-to-world pose."""
        ...
