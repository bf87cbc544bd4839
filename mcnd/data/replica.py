"""Replica / NICE-SLAM layout: results/frame%06d.jpg, results/depth%06d.png, traj.txt.

traj.txt holds one camera-to-world pose a line, 16 numbers row-major.
Intrinsics come from cam.json / cam_params.json in the folder or its parent
(flat or Replica form, see camera.py); depth is uint16 at 6553.5 units per
metre unless the camera file says otherwise. Replica has no timestamps:
frame k is at k / 30 s.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from mcnd.data.camera import find_camera_file, read_camera_file
from mcnd.data.files import FileSequence, FrameFiles, check_pose, require_empty_dir
from mcnd.data.sequence import Sequence
from mcnd.errors import InputError
from mcnd.types import Frame, Intrinsics

REPLICA_DEPTH_SCALE = 6553.5
REPLICA_FPS = 30.0
_NUMBERED = re.compile(r"^(frame|depth)(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)


def is_replica(path: Path) -> bool:
    """A folder with results/frame*.jpg (or .png) and results/depth*.png."""
    res = path / "results"
    return res.is_dir() and any(res.glob("frame*")) and any(res.glob("depth*"))


def read_traj(path: Path) -> list[np.ndarray]:
    """Camera-to-world poses of a 16-numbers-a-line file; InputError on bad lines."""
    poses = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(path, f"line {n}: not a list of numbers") from None
        if len(vals) != 16:
            raise InputError(path, f"line {n}: expected 16 numbers, got {len(vals)}")
        poses.append(check_pose(np.array(vals).reshape(4, 4), path, f"line {n}"))
    return poses


def open_replica(
    path: str | Path,
    *,
    stride: int = 1,
    max_frames: int | None = None,
    resize: tuple[int, int] | None = None,
    camera: str | Path | None = None,
) -> FileSequence:
    """Open a Replica-layout folder; counts, poses and camera are checked here."""
    path = Path(path)
    res = path / "results"
    if not res.is_dir():
        raise InputError(path, "not a Replica folder (no results/ inside)")
    colour: dict[int, Path] = {}
    depth: dict[int, Path] = {}
    for f in res.iterdir():
        m = _NUMBERED.match(f.name)
        if m:
            (colour if m.group(1).lower() == "frame" else depth)[int(m.group(2))] = f
    for idx in sorted(set(colour) ^ set(depth)):
        have, lack = ("frame", "depth") if idx in colour else ("depth", "frame")
        raise InputError(
            res,
            f"{have} {idx} has no matching {lack} image ({len(colour)} colour, {len(depth)} depth images)",
        )
    ids = sorted(colour)
    if not ids:
        raise InputError(res, "no frame*.jpg / depth*.png images")

    traj = path / "traj.txt"
    poses: list[np.ndarray | None] = [None] * len(ids)
    if traj.is_file():
        read = read_traj(traj)
        if len(read) != len(ids):
            raise InputError(traj, f"{len(read)} poses for {len(ids)} frames (counts must match)")
        poses = list(read)

    cam_path = Path(camera) if camera is not None else find_camera_file(path)
    if cam_path is None:
        raise InputError(
            path, "no cam.json or cam_params.json in the folder or its parent (give --camera FILE)"
        )
    spec = read_camera_file(cam_path)
    scale = spec.depth_scale if spec.depth_scale is not None else REPLICA_DEPTH_SCALE
    frames = [
        FrameFiles(rgb=colour[k], depth=depth[k], timestamp=k / REPLICA_FPS, pose=poses[j])
        for j, k in enumerate(ids)
    ]
    return FileSequence(
        path,
        "replica",
        frames,
        spec.intrinsics,
        scale,
        stride=stride,
        max_frames=max_frames,
        resize=resize,
    )


def write_cam_json(path: str | Path, intr: Intrinsics, depth_scale: float) -> None:
    """The flat camera file: {width, height, fx, fy, cx, cy, depth_scale}."""
    Path(path).write_text(
        json.dumps(
            {
                "width": intr.width,
                "height": intr.height,
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.cx,
                "cy": intr.cy,
                "depth_scale": depth_scale,
            },
            indent=2,
        )
        + "\n"
    )


class ReplicaWriter:
    """Writes frames in the Replica layout; traj.txt and cam.json at close.

    Use as a context manager. jpg_quality 95 by default; depth as uint16 PNG
    at depth_scale units per metre (values beyond 65535 are clipped to 0).
    """

    def __init__(
        self,
        out_dir: str | Path,
        intrinsics: Intrinsics,
        depth_scale: float = REPLICA_DEPTH_SCALE,
        jpg_quality: int = 95,
        write_cam: bool = True,
    ):
        self.out = Path(out_dir)
        self.intr = intrinsics
        self.depth_scale = depth_scale
        self.jpg_quality = jpg_quality
        self.write_cam = write_cam
        self.poses: list[np.ndarray] = []

    def __enter__(self) -> ReplicaWriter:
        (self.out / "results").mkdir(parents=True, exist_ok=True)
        return self

    def write(self, frame: Frame) -> None:
        i = len(self.poses)
        res = self.out / "results"
        bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
        cv2.imwrite(
            str(res / f"frame{i:06d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality]
        )
        d = np.nan_to_num(frame.depth.astype(np.float64), nan=0.0, posinf=0.0) * self.depth_scale
        d = np.where((d > 65535) | (d < 0), 0, np.round(d)).astype(np.uint16)
        cv2.imwrite(str(res / f"depth{i:06d}.png"), d)
        self.poses.append(np.eye(4) if frame.pose is None else np.asarray(frame.pose, np.float64))

    def __exit__(self, *exc) -> None:
        with open(self.out / "traj.txt", "w") as f:
            for T in self.poses:
                f.write(" ".join(f"{v:.10f}" for v in T.reshape(-1)) + "\n")
        if self.write_cam:
            write_cam_json(self.out / "cam.json", self.intr, self.depth_scale)


def write_replica_sequence(
    seq: Sequence, out_dir: str | Path, indices: Iterable[int] | None = None
) -> Path:
    """Write frames of `seq` (all, or `indices`) in the Replica layout with cam.json.

    A Replica traj.txt needs a pose for every frame: a source with no GT at
    all is written without traj.txt; one with some frames lacking GT is an
    InputError (a made-up pose would pass for ground truth).
    """
    idx = list(range(len(seq))) if indices is None else list(indices)
    poses = seq.gt_poses()
    missing = [i for i in idx if poses[i] is None]
    if missing and len(missing) < len(idx):
        raise InputError(
            seq.path,
            f"{len(missing)} of {len(idx)} frames have no GT pose (first: frame {missing[0]}); "
            "the Replica layout needs one for every frame or none",
        )
    out = Path(out_dir)
    require_empty_dir(out)
    with ReplicaWriter(out, seq.intrinsics) as w:
        for i in idx:
            w.write(seq.frame(i))
    if missing:
        (out / "traj.txt").unlink()
    return out
