"""ScanNet export layout (the SensReader output): color/N.jpg, depth/N.png, pose/N.txt.

intrinsic/intrinsic_depth.txt is a 4x4 matrix for the depth camera; the
image size is the depth images' (read from the first one at open). Colour
is resized to the depth size. Depth is uint16 millimetres (scale 1000).
pose/N.txt is a 4x4 camera-to-world matrix; ScanNet marks frames whose
tracking failed with -inf / nan, and those frames get no pose. Frames are
at N / 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnd.data.camera import read_camera_file
from mcnd.data.files import FileSequence, FrameFiles, check_pose, image_size
from mcnd.errors import InputError
from mcnd.types import Intrinsics

SCANNET_DEPTH_SCALE = 1000.0
SCANNET_FPS = 30.0


def is_scannet(path: Path) -> bool:
    return all((path / d).is_dir() for d in ("color", "depth", "pose"))


def _numbered(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    out = {}
    for f in folder.iterdir():
        if f.suffix.lower() in suffixes and f.stem.isdigit():
            out[int(f.stem)] = f
    return out


def read_matrix(path: Path, what: str) -> np.ndarray:
    """A whitespace-separated 4x4 matrix file (16 numbers)."""
    if not path.is_file():
        raise InputError(path, f"{what} file is missing")
    try:
        vals = [float(v) for v in path.read_text().split()]
    except ValueError:
        raise InputError(path, f"{what} file is not a list of numbers") from None
    if len(vals) != 16:
        raise InputError(path, f"{what} file must hold a 4x4 matrix (16 numbers), got {len(vals)}")
    return np.array(vals, dtype=np.float64).reshape(4, 4)


def read_pose(path: Path) -> np.ndarray | None:
    """Camera-to-world pose of one frame, or None where ScanNet marks it invalid (inf/nan)."""
    T = read_matrix(path, "pose")
    if not np.all(np.isfinite(T)):
        return None
    return check_pose(T, path, "pose")


def open_scannet(
    path: str | Path,
    *,
    stride: int = 1,
    max_frames: int | None = None,
    resize: tuple[int, int] | None = None,
    camera: str | Path | None = None,
) -> FileSequence:
    """Open a ScanNet export folder; counts, poses and intrinsics are checked here."""
    path = Path(path)
    colour = _numbered(path / "color", (".jpg", ".jpeg", ".png"))
    depth = _numbered(path / "depth", (".png",))
    poses = _numbered(path / "pose", (".txt",))
    if not depth:
        raise InputError(path / "depth", "no N.png depth images")
    for name, files in (("color", colour), ("pose", poses)):
        if set(files) != set(depth):
            lack = sorted(set(depth) - set(files))
            extra = sorted(set(files) - set(depth))
            detail = (
                f"no {name} for frame {lack[0]}"
                if lack
                else f"{name} {extra[0]} has no depth image"
            )
            raise InputError(
                path / name, f"{len(files)} {name} files for {len(depth)} depth images ({detail})"
            )
    ids = sorted(depth)

    if camera is not None:
        spec = read_camera_file(camera)
        intr = spec.intrinsics
        scale = spec.depth_scale if spec.depth_scale is not None else SCANNET_DEPTH_SCALE
    else:
        K = read_matrix(path / "intrinsic" / "intrinsic_depth.txt", "intrinsics")
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(
                path / "intrinsic" / "intrinsic_depth.txt",
                "intrinsics must be finite with fx, fy > 0",
            )
        w, h = image_size(depth[ids[0]])
        intr = Intrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        scale = SCANNET_DEPTH_SCALE
    frames = [
        FrameFiles(
            rgb=colour[k], depth=depth[k], timestamp=k / SCANNET_FPS, pose=read_pose(poses[k])
        )
        for k in ids
    ]
    return FileSequence(
        path,
        "scannet",
        frames,
        intr,
        scale,
        stride=stride,
        max_frames=max_frames,
        resize=resize,
        colour_to_depth=True,
    )
