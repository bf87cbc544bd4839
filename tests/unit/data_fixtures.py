"""Tiny RGB-D sequences written to disk in each layout, for the data tests.

The frames are a colour gradient over a depth ramp, with rigid c2w poses that
move along x and turn about y; sizes are a few dozen pixels so every test
writes and reads in milliseconds.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mcnd.types import Frame, Intrinsics

INTR = Intrinsics(width=32, height=24, fx=30.0, fy=31.0, cx=15.5, cy=11.5)


def down_pose(x: float, y: float, h: float) -> np.ndarray:
    """c2w of a camera at (x, y, h) looking straight down (-z)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, h]
    return T


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_y(0.05 * i)
    T[:3, 3] = [0.02 * i, -0.01 * i, 0.5]
    return T


def make_frames(n: int, intr: Intrinsics = INTR, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    ramp = np.linspace(1.0, 3.0, intr.width, dtype=np.float32)[None, :].repeat(intr.height, 0)
    out = []
    for i in range(n):
        # smooth, channel-distinct colour (survives jpg; a BGR/RGB swap shows)
        v, u = np.mgrid[0 : intr.height, 0 : intr.width]
        rgb = np.stack([u * 200 // intr.width, v * 200 // intr.height, 0 * u + 40 + 10 * i], -1)
        rgb = (rgb + rng.integers(0, 4, rgb.shape)).astype(np.uint8)
        depth = ramp + 0.1 * i
        depth[0, 0] = 0.0  # one invalid pixel
        out.append(Frame(index=i, timestamp=i / 30, rgb=rgb, depth=depth, pose=pose(i)))
    return out


def write_replica(
    root: Path, frames: list[Frame], intr: Intrinsics = INTR, cam: str = "flat"
) -> Path:
    """root/seq in the Replica layout; cam: flat (seq/cam.json), replica (root/cam_params.json), none."""
    from mcnd.data.replica import ReplicaWriter

    seq = root / "seq"
    with ReplicaWriter(seq, intr, write_cam=cam == "flat") as w:
        for f in frames:
            w.write(f)
    if cam == "replica":
        (root / "cam_params.json").write_text(
            json.dumps(
                {
                    "camera": {
                        "w": intr.width,
                        "h": intr.height,
                        "fx": intr.fx,
                        "fy": intr.fy,
                        "cx": intr.cx,
                        "cy": intr.cy,
                        "scale": 6553.5,
                    }
                }
            )
        )
    return seq


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def write_tum(
    root: Path,
    frames: list[Frame],
    name: str = "rgbd_dataset_freiburg1_xyz",
    depth_offset_s: float = 0.004,
    gt_times: np.ndarray | None = None,
) -> Path:
    """A hand-written TUM folder: rgb at the frame times, depth `depth_offset_s` later.

    groundtruth.txt holds the fixture poses at gt_times (default: frame times),
    where pose(t) follows pose(i) with i = t * 30.
    """
    seq = root / name
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    rgb_lines, depth_lines = ["# colour\n"], ["# depth\n"]
    for f in frames:
        t = 1000.0 + f.timestamp
        cv2.imwrite(str(seq / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        td = t + depth_offset_s
        d = np.round(f.depth * 5000).astype(np.uint16)
        cv2.imwrite(str(seq / "depth" / f"{td:.6f}.png"), d)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png\n")
    (seq / "rgb.txt").write_text("".join(rgb_lines))
    (seq / "depth.txt").write_text("".join(depth_lines))
    times = np.array([f.timestamp for f in frames]) if gt_times is None else gt_times
    gt = ["# timestamp tx ty tz qx qy qz qw\n"]
    for t in times:
        T = pose(int(round(t * 30)))
        q = quat_xyzw(T[:3, :3])
        gt.append(f"{1000.0 + t:.6f} " + " ".join(f"{v:.9f}" for v in [*T[:3, 3], *q]) + "\n")
    (seq / "groundtruth.txt").write_text("".join(gt))
    return seq


def write_scannet(
    root: Path, frames: list[Frame], intr: Intrinsics = INTR, colour_scale: int = 2
) -> Path:
    """A ScanNet export folder; colour images `colour_scale` times the depth size."""
    seq = root / "scene0000_00"
    for d in ("color", "depth", "pose", "intrinsic"):
        (seq / d).mkdir(parents=True)
    for i, f in enumerate(frames):
        big = cv2.resize(
            f.rgb,
            (intr.width * colour_scale, intr.height * colour_scale),
            interpolation=cv2.INTER_NEAREST,
        )
        cv2.imwrite(str(seq / "color" / f"{i}.jpg"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(seq / "depth" / f"{i}.png"), np.round(f.depth * 1000).astype(np.uint16))
        np.savetxt(seq / "pose" / f"{i}.txt", f.pose)
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = intr.fx, intr.fy, intr.cx, intr.cy
    np.savetxt(seq / "intrinsic" / "intrinsic_depth.txt", K)
    return seq
