"""Replica / NICE-SLAM layout: results/frame%06d.jpg, results/depth%06d.png, traj.txt.

traj.txt holds one camera-to-world pose a line, 16 numbers row-major.
Intrinsics come from cam.json / cam_params.json in the folder or its parent.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mcnd.types import Frame, Intrinsics

REPLICA_DEPTH_SCALE = 6553.5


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
