"""Absolute trajectory error (ATE), as evo's `evo_ape ... --align [--correct_scale]`.

Trajectory files, one pose a line ('#' comments and blank lines skipped):
- TUM: `timestamp tx ty tz qx qy qz qw` (8 numbers), camera-to-world;
- matrix: 16 numbers, a row-major 4x4 camera-to-world (Replica traj.txt),
  or 17: a timestamp then the 16.
Estimate and GT are associated by nearest timestamp (within max_dt, each
estimate to its closest GT stamp, evo's `matching_time_indices`) when both
have timestamps; when only one has them and the lengths differ, the other's
pose i is stamped i / 30 s (the Replica / mcnd frame clock, `fps`); else by
index (equal lengths required).

Alignment of the estimate onto GT: `se3` (Umeyama, rotation + translation),
`sim3` (Umeyama with scale), `origin` (the first matched estimate pose put
on the first GT pose, evo's --align_origin), `none`. The ATE is the
statistics of ||t_gt - t_aligned_est|| (evo's APE translation part), in cm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcnd.errors import InputError

ALIGNMENTS = ("se3", "sim3", "origin", "none")
MAX_DT_S = 0.02
FPS = 30.0


@dataclass
class Trajectory:
    """poses: (N, 4, 4) camera-to-world; timestamps: (N,) seconds or None."""

    poses: np.ndarray
    timestamps: np.ndarray | None = None
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) qx qy qz qw (normalised here) -> (3, 3)."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a TUM-format or 16-numbers-a-line file (a folder: its traj.txt).

    InputError naming the file and line on anything unreadable.
    """
    from mcnd.data.files import check_pose

    path = Path(path)
    if path.is_dir():  # a sequence or run folder: its traj.txt
        if not (path / "traj.txt").is_file():
            raise InputError(path, "folder has no traj.txt")
        path = path / "traj.txt"
    if not path.is_file():
        raise InputError(path, "trajectory file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read trajectory ({e})") from None
    stamps, poses, width = [], [], None
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            vals = np.array([float(v) for v in s.replace(",", " ").split()])
        except ValueError:
            raise InputError(path, f"line {n}: not a list of numbers") from None
        if len(vals) not in (8, 16, 17):
            raise InputError(
                path,
                f"line {n}: expected 8 numbers (t tx ty tz qx qy qz qw) or 16 (a 4x4 pose), "
                f"got {len(vals)}",
            )
        if width is not None and len(vals) != width:
            raise InputError(path, f"line {n}: {len(vals)} numbers, earlier lines have {width}")
        width = len(vals)
        if not np.all(np.isfinite(vals)):
            raise InputError(path, f"line {n}: non-finite value")
        if len(vals) == 8:
            q = vals[4:8]
            if not 0.9 < np.linalg.norm(q) < 1.1:
                raise InputError(path, f"line {n}: quaternion is not unit length")
            T = np.eye(4)
            T[:3, :3] = _quat_to_matrix(q)
            T[:3, 3] = vals[1:4]
            stamps.append(vals[0])
        else:
            if len(vals) == 17:
                stamps.append(vals[0])
            T = check_pose(vals[-16:].reshape(4, 4), path, f"line {n}")
        poses.append(T)
    if not poses:
        raise InputError(path, "no poses in trajectory file")
    t = np.array(stamps) if stamps else None
    if t is not None and np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        return Trajectory(np.stack(poses)[order], t[order], path)
    return Trajectory(np.stack(poses), t, path)


def write_tum(path: str | Path, poses: np.ndarray, timestamps) -> None:
    """Write (N, 4, 4) camera-to-world poses as `t tx ty tz qx qy qz qw` lines (atomic)."""
    from mcnd.data.tum import tum_line
    from mcnd.fileio import write_atomic

    text = "".join(tum_line(t, T) for t, T in zip(timestamps, poses, strict=True))
    write_atomic(path, text.encode())


def _nearest(a: np.ndarray, b: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """For each a[i], the nearest sorted b[j] within max_dt -> (i, j) index arrays."""
    right = np.clip(np.searchsorted(b, a), 0, len(b) - 1)
    left = np.clip(right - 1, 0, len(b) - 1)
    pick = np.where(np.abs(b[left] - a) <= np.abs(b[right] - a), left, right)
    ok = np.abs(b[pick] - a) <= max_dt
    return np.flatnonzero(ok), pick[ok]


def _stamped(t: Trajectory, fps: float) -> Trajectory:
    """t itself if it has timestamps, else a copy with pose i stamped i / fps."""
    if t.timestamps is not None:
        return t
    return Trajectory(t.poses, np.arange(len(t)) / fps, t.path)


def associate(
    est: Trajectory, gt: Trajectory, max_dt: float = MAX_DT_S, fps: float | None = FPS
) -> tuple[np.ndarray, np.ndarray]:
    """Matched indices (i_est, i_gt).

    With timestamps on both sides: every pose of the shorter trajectory is
    matched to the nearest stamp of the longer within max_dt (evo's
    associate_trajectories). When only one side has them: by index if the
    lengths agree, else (fps given) the other side's pose i is stamped
    i / fps (Replica's traj.txt lists every frame of a 30 fps sequence, and
    mcnd stamps frame i at i / 30). Without timestamps: by index, lengths
    must agree.
    """
    one_sided = (est.timestamps is None) != (gt.timestamps is None)
    if one_sided and fps and len(est) != len(gt):
        est, gt = _stamped(est, fps), _stamped(gt, fps)
    if est.timestamps is not None and gt.timestamps is not None:
        if len(gt) > len(est):
            return _nearest(est.timestamps, gt.timestamps, max_dt)
        ig, ie = _nearest(gt.timestamps, est.timestamps, max_dt)
        return ie, ig
    if len(est) != len(gt):
        raise InputError(
            est.path,
            f"{len(est)} poses vs {len(gt)} in {gt.path} and no timestamps in both to match by",
        )
    idx = np.arange(len(est))
    return idx, idx


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """R (3, 3), t (3,), s minimising sum ||dst_i - (s R src_i + t)||^2 (Umeyama 1991).

    src, dst: (N, 3). With fewer than 3 non-collinear points the rotation is
    not unique; the SVD's choice is returned.
    """
    mx, my = src.mean(0), dst.mean(0)
    xc, yc = src - mx, dst - my
    sigma_x = (xc * xc).sum() / len(src)
    cov = yc.T @ xc / len(src)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / sigma_x) if with_scale and sigma_x > 0 else 1.0
    t = my - s * R @ mx
    return R, t, s


def alignment(est_poses: np.ndarray, gt_poses: np.ndarray, align: str) -> tuple[np.ndarray, float]:
    """(4, 4) similarity S (rotation, translation; scale applied separately) and scale s such
    that est aligned = S @ est with translation scaled: p' = s R p + t."""
    if align not in ALIGNMENTS:
        raise InputError("--align", f"unknown alignment {align!r} (known: {', '.join(ALIGNMENTS)})")
    S = np.eye(4)
    if align == "none":
        return S, 1.0
    if align == "origin":
        return gt_poses[0] @ np.linalg.inv(est_poses[0]), 1.0
    R, t, s = umeyama(est_poses[:, :3, 3], gt_poses[:, :3, 3], with_scale=(align == "sim3"))
    S[:3, :3], S[:3, 3] = R, t
    return S, s


def apply_alignment(poses: np.ndarray, S: np.ndarray, s: float) -> np.ndarray:
    """Poses (N, 4, 4) mapped by p -> s R p + t (orientation rotated by R)."""
    out = poses.copy()
    out[:, :3, :3] = S[:3, :3] @ poses[:, :3, :3]
    out[:, :3, 3] = s * poses[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


@dataclass
class AteResult:
    """ATE statistics (cm) of matched positions after alignment."""

    rmse_cm: float
    mean_cm: float
    median_cm: float
    std_cm: float
    max_cm: float
    matched: int
    align: str
    scale: float
    transform: np.ndarray  # (4, 4) rotation + translation applied to the estimate
    errors_cm: np.ndarray = field(repr=False)  # (matched,)
    gt_positions: np.ndarray = field(repr=False)  # (matched, 3)
    est_positions: np.ndarray = field(repr=False)  # (matched, 3) aligned

    def to_dict(self) -> dict:
        return {
            "rmse_cm": self.rmse_cm,
            "mean_cm": self.mean_cm,
            "median_cm": self.median_cm,
            "std_cm": self.std_cm,
            "max_cm": self.max_cm,
            "matched": self.matched,
            "align": self.align,
            "scale": self.scale,
            "transform": self.transform.tolist(),
        }


def _stats(e_m: np.ndarray, **kw) -> AteResult:
    e = e_m * 100
    return AteResult(
        rmse_cm=float(np.sqrt(np.mean(e * e))),
        mean_cm=float(np.mean(e)),
        median_cm=float(np.median(e)),
        std_cm=float(np.std(e)),
        max_cm=float(np.max(e)),
        matched=len(e),
        errors_cm=e,
        **kw,
    )


def ate(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    max_dt: float = MAX_DT_S,
    fps: float | None = FPS,
) -> AteResult:
    """ATE of one estimate against its GT."""
    return global_ate([est], [gt], align, max_dt, fps)[0]


def global_ate(
    ests: list[Trajectory],
    gts: list[Trajectory],
    align: str = "se3",
    max_dt: float = MAX_DT_S,
    fps: float | None = FPS,
) -> tuple[AteResult, list[AteResult]]:
    """Several agents' estimates (in one shared frame) aligned to GT with ONE transform.

    Returns the result over all matched poses and each agent's share of it
    (same transform). For `origin`, the first agent's first matched pose
    anchors the alignment.
    """
    if len(ests) != len(gts) or not ests:
        raise InputError("trajectories", "give estimate and GT trajectories in pairs")
    E, G, counts = [], [], []
    for e, g in zip(ests, gts, strict=True):
        ie, ig = associate(e, g, max_dt, fps)
        if len(ie) < (1 if align in ("origin", "none") else 3):
            raise InputError(e.path, f"only {len(ie)} poses match {g.path} (max dt {max_dt} s)")
        E.append(e.poses[ie])
        G.append(g.poses[ig])
        counts.append(len(ie))
    est_all, gt_all = np.concatenate(E), np.concatenate(G)
    S, s = alignment(est_all, gt_all, align)
    aligned = apply_alignment(est_all, S, s)
    err = np.linalg.norm(aligned[:, :3, 3] - gt_all[:, :3, 3], axis=1)
    kw = dict(align=align, scale=s, transform=S)
    total = _stats(err, gt_positions=gt_all[:, :3, 3], est_positions=aligned[:, :3, 3], **kw)
    per, a = [], 0
    for c in counts:
        sl = slice(a, a + c)
        per.append(
            _stats(err[sl], gt_positions=gt_all[sl, :3, 3], est_positions=aligned[sl, :3, 3], **kw)
        )
        a += c
    return total, per
