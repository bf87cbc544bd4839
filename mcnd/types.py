"""Typed values shared across mcnd (not string-keyed dicts)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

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
class TrackQuality:
    """How one frame's pose was judged (mcnd.tracking.recovery).

    estimator: flow (DIS + DBA), icp (the point-to-plane ICP fallback), reloc
    (relocalised against an earlier keyframe), reinit (a restart at the last
    accepted pose after a long loss) or none (lost); inliers: share
    of the keyframe's points with confident flow (nan when not measured);
    depth_valid: share of the frame's pixels with depth; agreement: share of
    the warped keyframe's depth that agrees with the frame's (nan without
    depth); step_m / step_deg: the motion since the last accepted pose, and
    within_bound: whether that is physically possible in the time between.
    For icp, inliers is the ICP fitness (share of keyframe points matched).
    """

    estimator: str
    inliers: float
    depth_valid: float
    agreement: float
    step_m: float
    step_deg: float
    within_bound: bool
    conditioning: float = float("nan")  # icp: smallest / largest information eigenvalue
    texture: float = float("nan")  # share of the image with intensity gradient


@dataclass
class TrackResult:
    """What a pose source (the tracker, or GT poses) says about one frame.

    pose: (4, 4) camera-to-world estimate of this frame; keyframe_id: the id
    of the keyframe this frame became, or None; updated_keyframes: keyframe
    id -> refined (4, 4) camera-to-world pose, for keyframes whose pose
    changed in this step (window BA, loop closure); loop_closed: a loop
    closure ran in this step.

    state: "ok" (tracked by the main path, trusted: may train the map),
    "weak" (a pose from the fallback estimator, a relocalisation, or without
    depth to check it: kept in the trajectory, never used for mapping) or
    "lost" (no pose could be verified: the last accepted pose is repeated);
    relocalised: this frame's pose came from relocalisation against an
    earlier keyframe; interpolated: numbers (0-based, in tracking order) of
    earlier lost frames whose poses this step re-solved by interpolation;
    quality: the measurements behind the state (None for GT poses); revisit:
    the older keyframe that answered this frame's keyframe decision (its view
    already seen: the camera came back), which the frame is tracked against
    from now on, or None.
    """

    pose: np.ndarray
    keyframe_id: int | None = None
    updated_keyframes: dict[int, np.ndarray] | None = None
    loop_closed: bool = False
    state: str = "ok"
    relocalised: bool = False
    interpolated: list[int] | None = None
    quality: TrackQuality | None = None
    revisit: int | None = None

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

    def snapshot(self) -> Any:
        """Its state between two frames, for a resume (picklable; see restore)."""
        ...

    def restore(self, state: Any) -> None:
        """Continue from snapshot() (a source built with the same settings)."""
        ...
