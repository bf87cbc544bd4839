"""TUM RGB-D layout: rgb.txt, depth.txt, groundtruth.txt, rgb/ and depth/ images.

rgb.txt / depth.txt: `timestamp filename` a line ('#' comments).
groundtruth.txt: `timestamp tx ty tz qx qy qz qw`, the colour camera's
optical centre in the world (camera-to-world, OpenCV axes). Colour and
depth are associated by nearest timestamp within 20 ms (each depth image
used at most once); GT is interpolated to the colour timestamps (linear
translation, slerp rotation); frames outside the GT time range, or inside
a gap of more than `MAX_GT_GAP_S`, get no pose. Depth is uint16 at 5000
units per metre. Intrinsics: freiburg1/2/3 by folder name, else the ROS
default; a cam.json in the folder, or --camera, overrides them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnd.data.camera import read_camera_file, tum_intrinsics_for
from mcnd.data.files import FileSequence, FrameFiles, require_empty_dir
from mcnd.data.sequence import Sequence
from mcnd.errors import InputError

TUM_DEPTH_SCALE = 5000.0
MAX_ASSOC_DT_S = 0.02
MAX_GT_GAP_S = 0.5


def is_tum(path: Path) -> bool:
    return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """(N,) timestamps and N file names of an rgb.txt / depth.txt, sorted by time."""
    if not path.is_file():
        raise InputError(path, "file is missing")
    stamps, names = [], []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            t = float(parts[0])
        except ValueError:
            raise InputError(path, f"line {n}: expected 'timestamp filename'") from None
        if len(parts) < 2 or not np.isfinite(t):
            raise InputError(path, f"line {n}: expected 'timestamp filename'")
        stamps.append(t)
        names.append(parts[1])
    order = np.argsort(np.array(stamps), kind="stable")
    return np.array(stamps, dtype=np.float64)[order], [names[i] for i in order]


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(M,) timestamps and (M, 7) tx ty tz qx qy qz qw, sorted by time; InputError on bad lines."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            raise InputError(path, f"line {n}: not a list of numbers") from None
        if len(vals) != 8:
            raise InputError(
                path, f"line {n}: expected 8 numbers (t tx ty tz qx qy qz qw), got {len(vals)}"
            )
        if not np.all(np.isfinite(vals)):
            raise InputError(path, f"line {n}: pose has non-finite values")
        if abs(np.linalg.norm(vals[4:8]) - 1.0) > 1e-2:
            raise InputError(path, f"line {n}: quaternion is not unit length")
        rows.append(vals)
    if not rows:
        return np.zeros(0), np.zeros((0, 7))
    a = np.array(rows, dtype=np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a[:, 0], a[:, 1:]


def associate(
    a: np.ndarray, b: np.ndarray, max_dt: float = MAX_ASSOC_DT_S
) -> list[tuple[int, int]]:
    """Pairs (i, j) matching sorted times a[i] to its nearest b[j] within max_dt.

    Each j is used at most once (the closest a keeps it), as TUM's associate.py.
    """
    if len(a) == 0 or len(b) == 0:
        return []
    right = np.clip(np.searchsorted(b, a), 0, len(b) - 1)
    left = np.clip(right - 1, 0, len(b) - 1)
    pick = np.where(np.abs(b[left] - a) <= np.abs(b[right] - a), left, right)
    dt = np.abs(b[pick] - a)
    best: dict[int, tuple[float, int]] = {}
    for i in np.nonzero(dt <= max_dt)[0]:
        j = int(pick[i])
        if j not in best or dt[i] < best[j][0]:
            best[j] = (float(dt[i]), int(i))
    return sorted((i, j) for j, (_, i) in best.items())


def interpolate_poses(
    gt_t: np.ndarray, gt: np.ndarray, t: np.ndarray, max_gap: float = MAX_GT_GAP_S
) -> list[np.ndarray | None]:
    """(4, 4) poses at times t from GT samples (M,) / (M, 7): linear + slerp; None outside."""
    from scipy.spatial.transform import Rotation, Slerp

    out: list[np.ndarray | None] = [None] * len(t)
    if len(gt_t) == 0:
        return out
    if len(gt_t) == 1:
        inside = np.abs(t - gt_t[0]) <= 1e-6
        k = np.zeros(len(t), dtype=int)
    else:
        k = np.clip(np.searchsorted(gt_t, t, side="right") - 1, 0, len(gt_t) - 2)
        on_sample = np.minimum(np.abs(t - gt_t[k]), np.abs(gt_t[k + 1] - t)) <= 1e-6
        short_gap = gt_t[k + 1] - gt_t[k] <= max_gap
        inside = (t >= gt_t[0]) & (t <= gt_t[-1]) & (short_gap | on_sample)
    rots = Rotation.from_quat(gt[:, 3:7])  # scipy order is x y z w, as TUM's
    for i in np.nonzero(inside)[0]:
        k0 = int(k[i])
        if len(gt_t) == 1:
            R, p = rots[0].as_matrix(), gt[0, :3]
        else:
            t0, t1 = gt_t[k0], gt_t[k0 + 1]
            s = 0.0 if t1 == t0 else float((t[i] - t0) / (t1 - t0))
            R = Slerp([0.0, 1.0], rots[[k0, k0 + 1]])([s]).as_matrix()[0]
            p = (1 - s) * gt[k0, :3] + s * gt[k0 + 1, :3]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        out[i] = T
    return out


def open_tum(
    path: str | Path,
    *,
    stride: int = 1,
    max_frames: int | None = None,
    resize: tuple[int, int] | None = None,
    camera: str | Path | None = None,
) -> FileSequence:
    """Open a TUM RGB-D folder; lists, association, GT and camera are checked here."""
    path = Path(path)
    rgb_t, rgb_f = read_file_list(path / "rgb.txt")
    dep_t, dep_f = read_file_list(path / "depth.txt")
    if len(rgb_t) == 0 or len(dep_t) == 0:
        empty = "rgb.txt" if len(rgb_t) == 0 else "depth.txt"
        raise InputError(path / empty, "lists no images")
    pairs = associate(rgb_t, dep_t)
    if not pairs:
        raise InputError(
            path,
            f"no colour/depth pair within {MAX_ASSOC_DT_S * 1000:.0f} ms (rgb.txt vs depth.txt)",
        )
    times = np.array([rgb_t[i] for i, _ in pairs])

    gt_path = path / "groundtruth.txt"
    poses: list[np.ndarray | None] = [None] * len(pairs)
    if gt_path.is_file():
        gt_t, gt = read_groundtruth(gt_path)
        poses = interpolate_poses(gt_t, gt, times)

    intr, scale = tum_intrinsics_for(path), TUM_DEPTH_SCALE
    cam_path = Path(camera) if camera is not None else path / "cam.json"
    if camera is not None or cam_path.is_file():
        spec = read_camera_file(cam_path)
        intr = spec.intrinsics
        scale = spec.depth_scale if spec.depth_scale is not None else scale
    frames = [
        FrameFiles(rgb=path / rgb_f[i], depth=path / dep_f[j], timestamp=float(rgb_t[i]), pose=p)
        for (i, j), p in zip(pairs, poses, strict=True)
    ]
    return FileSequence(
        path, "tum", frames, intr, scale, stride=stride, max_frames=max_frames, resize=resize
    )


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world -> (7,) tx ty tz qx qy qz qw (qw >= 0)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(T, np.float64)[:3, :3]).as_quat()
    q = -q if q[3] < 0 else q
    return np.concatenate([np.asarray(T, np.float64)[:3, 3], q])


def tum_line(t: float, T: np.ndarray) -> str:
    """One `timestamp tx ty tz qx qy qz qw` line for a (4, 4) camera-to-world pose."""
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in pose_to_tum(T)) + "\n"


def write_tum_sequence(
    seq: Sequence, out_dir: str | Path, depth_scale: float = TUM_DEPTH_SCALE
) -> Path:
    """Write every frame of `seq` in the TUM layout (PNG colour and depth), with cam.json.

    groundtruth.txt lists the frames that have a GT pose. Timestamps are the
    sequence's; depth beyond 65535 / depth_scale metres is written as 0.
    """
    import cv2

    from mcnd.data.replica import write_cam_json

    out = Path(out_dir)
    require_empty_dir(out)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    header = "# written by mcnd\n# timestamp filename\n"
    rgb_lines, depth_lines, gt_lines = [header], [header], ["# timestamp tx ty tz qx qy qz qw\n"]
    last_t = -np.inf
    for i in range(len(seq)):
        f = seq.frame(i)
        t = float(f.timestamp)
        if not t > last_t:
            raise InputError(seq.path, f"frame {i}: timestamps must increase for the TUM layout")
        last_t = t
        name = f"{t:.6f}.png"
        cv2.imwrite(str(out / "rgb" / name), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        d = np.nan_to_num(f.depth.astype(np.float64), nan=0.0, posinf=0.0) * depth_scale
        d = np.where((d > 65535) | (d < 0), 0, np.round(d)).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / name), d)
        rgb_lines.append(f"{t:.6f} rgb/{name}\n")
        depth_lines.append(f"{t:.6f} depth/{name}\n")
        if f.pose is not None:
            gt_lines.append(tum_line(t, f.pose))
    (out / "rgb.txt").write_text("".join(rgb_lines))
    (out / "depth.txt").write_text("".join(depth_lines))
    if len(gt_lines) > 1:
        (out / "groundtruth.txt").write_text("".join(gt_lines))
    write_cam_json(out / "cam.json", seq.intrinsics, depth_scale)
    return out
