"""Tracking benchmark: mcnd's flow + DBA tracker vs Open3D frame-to-frame RGB-D odometry.

Both run on the same frames (preloaded, so file reading is not timed):
(a) a synthetic room at 320x240 with kinect noise (Replica layout; the
tour goes out and back, so it has loops), (b) the same kind of sequence,
another seed, converted to the TUM layout and read back through the TUM
loader, (c) the room once around (`--path loop`: the start is seen again
only at the end, so loop closure has a whole loop's drift to remove); plus
ablation rows of mcnd without loop closure, and on (c) without the
photometric term (flow alone, which drifts more). ATE RMSE is after SE(3)
Umeyama alignment (mcnd.eval.trajectory); "origin" aligns on the first pose
only, so it shows the drift that the SE(3) fit partly hides. Open3D uses
compute_rgbd_odometry with RGBDOdometryJacobianFromHybridTerm, each frame
against the previous one, chained.

    .venv/bin/python bench/tracking.py [--frames 600] [--threads 2] [--work /tmp/mcnd_bench_tracking]
    .venv/bin/python bench/tracking.py --data SEQ   # any loader layout with GT poses
    .venv/bin/python bench/tracking.py --data SEQ --frames 6000 --mcnd-only --threads 1
        # the tracker with loop closure alone (no ablation, no Open3D): a long loop's row
    .venv/bin/python bench/tracking.py --sweep --threads 1   # speed x noise x texture x layout

The sweep's rows report, beside ATE and fps, the frames the tracker flagged weak or
lost, the lost stretches it recovered from, and the largest estimated camera step.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass
class Row:
    sequence: str
    method: str
    frames: int
    ate_rmse_cm: float
    ate_max_cm: float
    ate_origin_cm: float
    ms_per_frame: float
    cpu_ms_per_frame: float
    keyframes: int = 0
    loop_closures: int = 0
    edges: int = 0
    weak: int = 0
    lost: int = 0
    recovered: int = 0  # lost stretches that ended in an accepted frame
    longest_lost: int = 0
    max_step_cm: float = 0.0  # largest estimated camera step between two frames
    last_cm: float = 0.0  # the last frame's position error, origin aligned (a loop's end)

    @property
    def fps(self) -> float:
        return 1000.0 / self.ms_per_frame


def _ate(poses: np.ndarray, frames) -> tuple[float, float, float]:
    """(SE(3)-aligned RMSE, its max, origin-aligned RMSE) in cm."""
    from mcnd.eval.trajectory import Trajectory, ate

    gt = np.stack([f.pose for f in frames])
    r = ate(Trajectory(poses), Trajectory(gt))
    o = ate(Trajectory(poses), Trajectory(gt), align="origin")
    return r.rmse_cm, r.max_cm, o.rmse_cm


def _last_cm(poses: np.ndarray, frames) -> float:
    """Position error (cm) of the last frame with the first estimate put on the first GT pose:
    after one loop, how far from its start the tracker thinks it is back."""
    A = frames[0].pose @ np.linalg.inv(poses[0])
    return float(np.linalg.norm((A @ poses[-1])[:3, 3] - frames[-1].pose[:3, 3]) * 100)


def _max_step_cm(poses: np.ndarray) -> float:
    c = poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).max() * 100) if len(c) > 1 else 0.0


def run_mcnd(
    name: str,
    frames,
    intrinsics,
    loop_closure: bool,
    photo: bool = True,
    recovery: bool = True,
    base=None,
) -> Row:
    """mcnd's tracker on preloaded frames; `base` (a TrackingConfig, default the
    preset's) is the configuration the row's switches start from."""
    from dataclasses import replace

    from mcnd.config import TrackingConfig
    from mcnd.tracking.tracker import make_tracker

    cfg = replace(base or TrackingConfig(), loop_closure=loop_closure)
    if not photo:
        cfg.photo_weight = 0.0
    if not recovery:
        cfg.fallback = cfg.relocalise = False
    tracker = make_tracker(cfg, intrinsics)
    t0, c0 = time.perf_counter(), time.process_time()
    for f in frames:
        tracker.track(f)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    traj = tracker.trajectory()
    rmse, mx, org = _ate(traj, frames)
    s = tracker.stats
    off = [
        w
        for w, on in (
            ("photometric term", photo),
            ("loop closure", loop_closure),
            ("fallback/reloc", recovery),
        )
        if not on
    ]
    method = "mcnd flow+DBA" + (f" (no {', no '.join(off)})" if off else "")
    n = len(frames)
    return Row(
        name,
        method,
        n,
        rmse,
        mx,
        org,
        1000 * wall / n,
        1000 * cpu / n,
        s.keyframes,
        s.loop_closures,
        s.edges,
        s.weak,
        s.lost,
        s.recoveries,
        s.longest_lost,
        _max_step_cm(traj),
        _last_cm(traj, frames),
    )


def run_open3d(name: str, frames, intrinsics) -> Row:
    from mcnd.eval.peers import open3d_odometry

    t0, c0 = time.perf_counter(), time.process_time()
    poses = open3d_odometry(((f.rgb, f.depth) for f in frames), intrinsics, frames[0].pose)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rmse, mx, org = _ate(poses, frames)
    n = len(frames)
    return Row(
        name,
        "Open3D f2f RGB-D odometry (hybrid)",
        n,
        rmse,
        mx,
        org,
        1000 * wall / n,
        1000 * cpu / n,
        max_step_cm=_max_step_cm(poses),
        last_cm=_last_cm(poses, frames),
    )


def synth_sequence(work: Path, frames: int, seed: int, path: str = "out-and-back") -> Path:
    """A one-agent synthetic room, 320x240, kinect noise (generated once, cached in work/).

    path: out-and-back (revisits at once, on the way back) or loop (once around the
    room: the start is seen again only at the end, after the drift of the whole loop)."""
    from mcnd.data.synth import SynthSpec, generate

    tag = "" if path == "out-and-back" else f"_{path}"
    out = work / f"room_{frames}_kinect_s{seed}{tag}"
    if not (out / "agent1").is_dir():
        spec = SynthSpec(
            agents=1, frames=frames, scene="room", noise="kinect", seed=seed, path=path
        )
        generate(out, spec)
    return out / "agent1"


def tum_sequence(work: Path, src: Path) -> Path:
    from mcnd.data import open_sequence
    from mcnd.data.tum import write_tum_sequence

    out = work / f"{src.parent.name}_tum"
    if not (out / "rgb.txt").is_file():
        write_tum_sequence(open_sequence(src), out)
    return out


def bench(
    name: str,
    path: Path,
    frames: int,
    skip_ablation: bool = False,
    photo_ablation: bool = False,
    base=None,
    mcnd_only: bool = False,
) -> list[Row]:
    from mcnd.data import open_sequence

    seq = open_sequence(path, max_frames=frames)
    fs = [seq.frame(i) for i in range(len(seq))]
    if any(f.pose is None for f in fs):
        raise SystemExit(f"{path}: every frame needs a GT pose for the ATE")
    label = f"{name} ({seq.layout}, {len(fs)} fr, {seq.intrinsics.width}x{seq.intrinsics.height})"
    rows = [run_mcnd(label, fs, seq.intrinsics, True, base=base)]
    print(fmt_row(rows[-1]), flush=True)
    if mcnd_only:
        return rows
    if not skip_ablation:
        rows.append(run_mcnd(label, fs, seq.intrinsics, False, base=base))
        print(fmt_row(rows[-1]), flush=True)
    if photo_ablation:
        for lc in (True, False):
            rows.append(run_mcnd(label, fs, seq.intrinsics, lc, photo=False, base=base))
            print(fmt_row(rows[-1]), flush=True)
    rows.append(run_open3d(label, fs, seq.intrinsics))
    print(fmt_row(rows[-1]), flush=True)
    return rows


HEADER = (
    "| sequence | method | ATE RMSE cm | ATE max cm | ATE origin cm | ms/frame | fps "
    "| CPU ms/frame | KFs | loops | weak | lost | recovered | max step cm | last cm |"
)


def fmt_row(r: Row) -> str:
    mine = r.keyframes > 0
    return (
        f"| {r.sequence} | {r.method} | {r.ate_rmse_cm:.2f} | {r.ate_max_cm:.2f} | "
        f"{r.ate_origin_cm:.2f} | "
        f"{r.ms_per_frame:.1f} | {r.fps:.1f} | {r.cpu_ms_per_frame:.1f} | "
        f"{r.keyframes or '-'} | {r.loop_closures if mine else '-'} | "
        f"{r.weak if mine else '-'} | {r.lost if mine else '-'} | "
        f"{r.recovered if mine else '-'} | {r.max_step_cm:.1f} | {r.last_cm:.1f} |"
    )


def sweep_sequence(work: Path, frames: int, noise: str, texture: float, size: str) -> Path:
    """One synthetic room for the sweep (generated once, cached in work/)."""
    from mcnd.data.camera import parse_size
    from mcnd.data.synth import SynthSpec, generate

    w, h = parse_size(size, "--sweep-size")
    out = work / f"sweep_{frames}_{noise}_t{texture:g}_{w}x{h}"
    if not (out / "agent1").is_dir():
        spec = SynthSpec(
            agents=1, frames=frames, width=w, height=h, noise=noise, texture=texture, seed=5
        )
        generate(out, spec)
    return out / "agent1"


def sweep(args, base=None) -> list[Row]:
    """Rows over camera speed (a frame stride on a dense sequence, timestamps kept),
    depth noise, texture and layout; mcnd and Open3D on every row."""
    from mcnd.data import open_sequence
    from mcnd.data.synth import motion_steps

    rows: list[Row] = []
    for noise in args.noises.split(","):
        for texture in (float(t) for t in args.textures.split(",")):
            src = sweep_sequence(args.work, args.sweep_frames, noise, texture, args.sweep_size)
            layouts = [("replica", src)]
            if noise in args.tum_noises.split(","):
                layouts.append(("tum", tum_sequence(args.work, src)))
            for layout, path in layouts:
                seq = open_sequence(path)
                for stride in (int(x) for x in args.strides.split(",")):
                    idx = list(range(0, len(seq), stride))[: args.row_frames]
                    fs = [seq.frame(i) for i in idx]
                    dm, dr = motion_steps(np.stack([f.pose for f in fs]))
                    label = (
                        f"{noise}, texture {texture:g}, {layout}, {100 * dm.mean():.1f} cm "
                        f"{np.rad2deg(dr).mean():.1f} deg/fr ({len(fs)} fr)"
                    )
                    for r in (run_mcnd(label, fs, seq.intrinsics, True, base=base),
                              run_open3d(label, fs, seq.intrinsics)):  # fmt: skip
                        rows.append(r)
                        print(fmt_row(r), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=600, help="frames per sequence")
    ap.add_argument(
        "--data", type=Path, help="benchmark this sequence instead of the synthetic ones"
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_tracking"))
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV threads")
    ap.add_argument("--no-tum", action="store_true", help="skip the TUM-layout sequence")
    ap.add_argument("--no-loop", action="store_true", help="skip the once-around-the-room sequence")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON here")
    ap.add_argument(
        "--mcnd-only", action="store_true", help="--data: only mcnd with loop closure (one row)"
    )
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="tracking.K=V",
        help="tracker config overrides for the mcnd rows (e.g. tracking.kf_flow_px=8)",
    )
    sw = ap.add_argument_group("sweep (--sweep: speed x noise x texture x layout)")
    sw.add_argument("--sweep", action="store_true", help="run the sweep instead")
    sw.add_argument("--strides", default="1,4", help="frame strides (camera speed)")
    sw.add_argument("--noises", default="kinect,strong", help="none, kinect, strong")
    sw.add_argument("--textures", default="1,0.3", help="texture contrast, 1 rich .. 0.1 weak")
    sw.add_argument("--tum-noises", default="kinect", help="noises also run in the TUM layout")
    sw.add_argument("--sweep-frames", type=int, default=240, help="frames generated per scene")
    sw.add_argument("--row-frames", type=int, default=80, help="frames tracked per row")
    sw.add_argument("--sweep-size", default="320x240")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))  # before open3d loads

    import cv2
    import torch

    from mcnd.config import load_config

    base = load_config(overrides=args.sets).tracking

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    rows: list[Row] = []
    if args.sweep:
        rows += sweep(args, base)
    elif args.data is not None:
        rows += bench(args.data.name, args.data, args.frames, base=base, mcnd_only=args.mcnd_only)
    else:
        rows += bench(
            "(a) synth room kinect",
            synth_sequence(args.work, args.frames, seed=0),
            args.frames,
            base=base,
        )
        if not args.no_loop:
            loop = synth_sequence(args.work, args.frames, seed=0, path="loop")
            rows += bench(
                "(c) synth room kinect, one loop", loop, args.frames, photo_ablation=True, base=base
            )
        if not args.no_tum:
            tum = tum_sequence(args.work, synth_sequence(args.work, args.frames, seed=1))
            rows += bench("(b) synth room kinect", tum, args.frames, skip_ablation=True, base=base)
    if args.json:
        args.json.write_text(json.dumps([asdict(r) | {"fps": r.fps} for r in rows], indent=1))


if __name__ == "__main__":
    main()
