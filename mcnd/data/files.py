"""A Sequence over image files on disk, shared by every layout's reader.

A reader (replica.py, tum.py, scannet.py) checks what is cheap to check at
open (file lists, counts, poses, camera) and builds one `FileSequence` from
a table of files; images are read, checked and resized only in `frame(i)`.
Stride, max-frames and resize are applied here, once for all layouts.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcnd.data.sequence import Sequence
from mcnd.errors import InputError
from mcnd.types import Frame, Intrinsics


@dataclass(frozen=True)
class FrameFiles:
    """One frame of a layout, before any stride: its files, time and GT pose (or None)."""

    rgb: Path
    depth: Path
    timestamp: float
    pose: np.ndarray | None


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; InputError when missing, corrupt, or not 8-bit colour."""
    import cv2

    if not path.is_file():
        raise InputError(path, "colour image is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "colour image cannot be decoded (corrupt or not an image)")
    if img.dtype != np.uint8:
        raise InputError(path, f"colour image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(path, f"colour image must have 3 channels, got shape {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit PNG (raw / depth_scale; 0 stays invalid)."""
    import cv2

    if not path.is_file():
        raise InputError(path, "depth image is missing")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(path, "depth image cannot be decoded (corrupt or not an image)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(
            path,
            f"depth image must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}",
        )
    return raw.astype(np.float32) / np.float32(depth_scale)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, read from disk; InputError when unreadable."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if img is None:
        raise InputError(path, "image is missing or cannot be decoded")
    return int(img.shape[1]), int(img.shape[0])


def check_pose(pose: np.ndarray, where: Path | str, what: str) -> np.ndarray:
    """A finite (4, 4) rigid transform (last row 0 0 0 1), float64; InputError otherwise."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(where, f"{what}: expected a 4x4 pose, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise InputError(where, f"{what}: pose has non-finite values")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(where, f"{what}: last row of the pose is not 0 0 0 1")
    R = pose[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputError(where, f"{what}: rotation part of the pose is not a rotation")
    return pose


def require_empty_dir(out: Path) -> None:
    """InputError unless `out` is absent or an empty folder (writers never mix sequences)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "output exists and is not an empty folder")


class FileSequence(Sequence):
    """Frames from a table of files, with stride / max-frames / resize applied.

    frames: every frame of the layout in order; native: intrinsics of the
    depth images on disk; depth_scale: raw units per metre; resize: (W, H)
    of the returned frames or None; colour_to_depth: resize colour images to
    the depth size (ScanNet) instead of requiring equal sizes.
    """

    def __init__(
        self,
        path: Path,
        layout: str,
        frames: Seq[FrameFiles],
        native: Intrinsics,
        depth_scale: float,
        *,
        stride: int = 1,
        max_frames: int | None = None,
        resize: tuple[int, int] | None = None,
        colour_to_depth: bool = False,
    ):
        if stride < 1:
            raise InputError("--stride", f"must be >= 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise InputError("--max-frames", f"must be >= 1, got {max_frames}")
        if not frames:
            raise InputError(path, f"{layout} sequence has no frames")
        self.path = Path(path)
        self.layout = layout
        self.native = native
        self.depth_scale = float(depth_scale)
        self.colour_to_depth = colour_to_depth
        picked = list(frames)[::stride]
        self._frames = picked[:max_frames] if max_frames is not None else picked
        self._source = list(range(0, len(frames), stride))[: len(self._frames)]
        for f in self._frames:  # a stat per file; decoding waits for frame(i)
            for file, what in ((f.rgb, "colour"), (f.depth, "depth")):
                if not file.is_file():
                    raise InputError(file, f"{what} image is missing")
        self.resize = (
            None
            if resize is None or tuple(resize) == (native.width, native.height)
            else tuple(resize)
        )
        self.intrinsics = native.scaled(*self.resize) if self.resize else native

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def has_gt_poses(self) -> bool:
        return any(f.pose is not None for f in self._frames)

    def gt_poses(self) -> list[np.ndarray | None]:
        return [None if f.pose is None else f.pose.copy() for f in self._frames]

    def timestamps(self) -> np.ndarray:
        """(N,) float64 seconds of every frame, without reading images."""
        return np.array([f.timestamp for f in self._frames], dtype=np.float64)

    def source_index(self, i: int) -> int:
        """Index of frame i in the layout's full list (before stride)."""
        return self._source[i]

    def files(self, i: int) -> FrameFiles:
        return self._frames[i]

    def frame(self, i: int) -> Frame:
        import cv2

        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range 0..{len(self) - 1}")
        f = self._frames[i]
        depth = read_depth(f.depth, self.depth_scale)
        rgb = read_rgb(f.rgb)
        want = (self.native.height, self.native.width)
        if depth.shape != want:
            raise InputError(
                f.depth,
                f"depth image is {depth.shape[1]}x{depth.shape[0]}, camera says {want[1]}x{want[0]}",
            )
        if rgb.shape[:2] != want:
            if not self.colour_to_depth:
                raise InputError(
                    f.rgb,
                    f"colour image is {rgb.shape[1]}x{rgb.shape[0]}, camera says {want[1]}x{want[0]}",
                )
            rgb = cv2.resize(rgb, (want[1], want[0]), interpolation=cv2.INTER_AREA)
        if self.resize:
            w, h = self.resize
            shrink = w < self.native.width
            rgb = cv2.resize(
                rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        return Frame(
            index=i,
            timestamp=f.timestamp,
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(depth, dtype=np.float32),
            pose=None if f.pose is None else f.pose.copy(),
        )
