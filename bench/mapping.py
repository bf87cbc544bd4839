"""Mapping benchmark: mcnd's mapper vs Open3D TSDF fusion on a synthetic room, GT poses.

    .venv/bin/python bench/mapping.py [--frames 300] [--rows full,no-triplane,no-hashgrid,no-oneblob,tsdf]
    .venv/bin/python bench/mapping.py --rows slam,o3d-slam --set mapping.threads=1   # full SLAM vs classical
                                      [--preset cpu] [--set mapping.iters=10 ...] [--work /tmp/mcnd_bench_mapping]
                                      [--room 7.2x5.8x2.9] [--speed 3.6]
    .venv/bin/python bench/mapping.py --sweep --speeds 0.5,2,5 --rooms 4,7,10 [--frames 300] [--tracker | --tracker-only]

Generates (once, cached under --work) a 1-agent room at 320x240 with mcnd's
synth (--room, --speed: its size and camera travel a frame), maps it with
each row's settings, and scores every mesh with
mcnd.eval.recon (200k points, both meshes culled to what the GT cameras saw):
Accuracy, Completion (cm), Completion ratio (< 5 cm), PSNR on training views
(mcnd rows), time per frame, mapping time per keyframe, map size. Rows `slam`
(mcnd with its tracker) and `o3d-slam` (Open3D frame-to-frame RGB-D odometry +
TSDF fusion of its poses) are the two full RGB-D SLAM pipelines side by side,
with ATE and the time ratio.

--sweep runs mcnd (GT poses; with --tracker also the tracker) beside Open3D
TSDF on every (room size, camera speed) pair, one at a time: a square-ish
room of width R m (depth 0.8 R) and mean travel S cm a frame, and prints
each row with mcnd's Acc/Comp as a ratio of TSDF's.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ABLATIONS = {
    "full": [],
    "no-triplane": ["field.use_triplane=false"],
    "no-hashgrid": ["field.use_hashgrid=false"],
    "no-oneblob": ["field.use_oneblob=false"],
}


def ensure_scene(
    work: Path, frames: int, seed: int, room: tuple[float, ...] = (), speed: float = 0.0
) -> Path:
    from mcnd.data.synth import SynthSpec, generate

    tag = f"room_{frames}f_seed{seed}"
    if room:
        tag += "_" + "x".join(f"{v:g}" for v in room)
    if speed:
        tag += f"_{speed:g}cm"
    d = work / tag
    if not (d / "mesh.ply").exists():
        spec = SynthSpec(
            agents=1,
            frames=frames,
            scene="room",
            width=320,
            height=240,
            seed=seed,
            room_m=tuple(room),
            speed_cm=speed,
        )
        generate(d, spec)
    return d


def run_mcnd(seq, preset: str, overrides: list[str], out: Path, gt_poses: bool = True) -> dict:
    import torch

    from mcnd.agent.pipeline import Pipeline, make_pose_source
    from mcnd.config import load_config, save_config

    # the tracker starts at the first GT pose here (tracking.init=gt) so that its mesh is
    # scored in the GT frame like the others; nothing else of the GT enters
    # PSNR over 5 rendered keyframes (after the timed loop), as before the cpu preset's 1
    cfg = load_config(
        preset,
        None,
        ["mapping.eval_views=5", *overrides] + ([] if gt_poses else ["tracking.init=gt"]),
    )
    if cfg.mapping.threads:
        torch.set_num_threads(cfg.mapping.threads)
    torch.manual_seed(0)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.toml")
    pipe = Pipeline.from_config(
        cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, gt_poses)
    )
    frames = [seq.frame(i) for i in range(len(seq))]  # preloaded: file reading is not timed
    t0, c0 = time.perf_counter(), time.process_time()
    for f in frames:
        pipe.step(f)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    pipe.write_outputs(out)
    rep = json.loads((out / "report.json").read_text())
    ate_cm = None
    if not gt_poses:
        import numpy as np

        from mcnd.eval.trajectory import Trajectory, ate

        gt = np.stack([f.pose for f in frames])
        ate_cm = ate(Trajectory(pipe.pose_source.trajectory()), Trajectory(gt)).rmse_cm
    return {
        "ate_cm": ate_cm,
        "time_per_frame_s": wall / len(seq),
        "cpu_per_frame_s": cpu / len(seq),
        "map_s_per_kf": rep["map_time_per_keyframe_s_excluding_first"],
        "map_cpu_s_per_kf": rep["map_cpu_time_per_keyframe_s_excluding_first"],
        "keyframes": rep["keyframes"],
        "submaps": rep["submaps"],
        "iters_per_kf": rep.get("map_iterations_per_keyframe_excluding_first"),
        "map_mb": rep["map_size_mb"],
        "psnr_db": rep.get("psnr_db"),
        "mesh": out / "mesh.ply",
    }


def run_tsdf(seq, voxel: float, out: Path, odometry: bool = False) -> dict:
    """Open3D TSDF fusion of the frames at GT poses, or (odometry) at the poses of
    Open3D's frame-to-frame RGB-D odometry (the classical SLAM peer, timed together)."""
    import numpy as np
    import open3d as o3d

    from mcnd.eval.peers import open3d_odometry
    from mcnd.eval.trajectory import Trajectory, ate
    from mcnd.mesh.tsdf import tsdf_fusion

    frames = [seq.frame(i) for i in range(len(seq))]  # preloaded: file reading is not timed
    gt = np.stack([f.pose for f in frames])
    t0, c0 = time.perf_counter(), time.process_time()
    poses = (
        open3d_odometry(((f.rgb, f.depth) for f in frames), seq.intrinsics, gt[0])
        if odometry
        else gt
    )
    mesh, n_vox = tsdf_fusion(
        ((f.rgb, f.depth, T) for f, T in zip(frames, poses, strict=True)), seq.intrinsics, voxel
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    return {
        "ate_cm": ate(Trajectory(poses), Trajectory(gt)).rmse_cm if odometry else None,
        "time_per_frame_s": wall / len(seq),
        "cpu_per_frame_s": cpu / len(seq),
        "map_s_per_kf": None,
        "map_cpu_s_per_kf": None,
        "keyframes": None,
        "submaps": None,
        "iters_per_kf": None,
        "map_mb": n_vox
        * (4 + 4 + 3)
        / 1e6,  # tsdf + weight + rgb8 per observed voxel (lower bound)
        "psnr_db": None,
        "mesh": out / "mesh.ply",
    }


def fmt(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def parse_room(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.lower().split("x")) if text else ()


def score(r: dict, scene: Path, cams, points: int) -> dict:
    from mcnd.eval.recon import evaluate_mesh

    m = evaluate_mesh(r["mesh"], scene / "mesh.ply", points=points, cameras=cams)
    r.update(acc=m.accuracy_cm, comp=m.completion_cm, ratio=m.completion_ratio_pct)
    return r


def sweep(args) -> None:
    """Every (room, speed) pair: mcnd (GT poses, and the tracker with --tracker) beside TSDF."""
    from mcnd.data import open_sequence

    speeds = [float(v) for v in args.speeds.split(",") if v]
    rooms = [float(v) for v in args.rooms.split(",") if v]
    table = []
    for room in rooms:
        for speed in speeds:
            size = (room, round(0.8 * room, 2), 2.8)
            scene = ensure_scene(args.work, args.frames, args.seed, size, speed)
            seq = open_sequence(scene / "agent1")
            cams = (seq.intrinsics, seq.gt_poses())
            tag = f"{scene.name}_{args.preset}"
            t = score(
                run_tsdf(seq, args.voxel, args.work / f"{tag}_tsdf"), scene, cams, args.points
            )
            kinds = [("gt", True)] if not args.tracker_only else []
            kinds += [("tracker", False)] if args.tracker or args.tracker_only else []
            for kind, gt in kinds:
                out = args.work / f"{tag}_{kind}"
                r = score(
                    run_mcnd(seq, args.preset, args.overrides, out, gt), scene, cams, args.points
                )
                row = {
                    "room_m": size,
                    "speed_cm": speed,
                    "poses": kind,
                    **{k: v for k, v in r.items() if k != "mesh"},
                    "tsdf": {k: t[k] for k in ("acc", "comp", "ratio")},
                }
                table.append(row)
                (out / "bench.json").write_text(json.dumps(row, default=str))
                print(json.dumps(row, default=str), flush=True)
    print(
        f"\nsweep: {args.frames} frames 320x240, preset {args.preset}, {args.points} points, culled"
    )
    hdr = (
        "| room m | cm/frame | poses | Acc cm (TSDF) | Comp cm (TSDF) | Comp % (TSDF) "
        "| Acc/TSDF | Comp/TSDF | map s/KF | map CPU s/KF | iters/KF | KFs | submaps | ATE cm |"
    )
    print(hdr)
    print("|" + "|".join("-" * len(c) for c in hdr.split("|")[1:-1]) + "|")
    for r in table:
        t = r["tsdf"]
        print(
            f"| {r['room_m'][0]:g}x{r['room_m'][1]:g} | {r['speed_cm']:g} | {r['poses']} | "
            f"{r['acc']:.2f} ({t['acc']:.2f}) | {r['comp']:.2f} ({t['comp']:.2f}) | "
            f"{r['ratio']:.1f} ({t['ratio']:.1f}) | {r['acc'] / t['acc']:.2f} | "
            f"{r['comp'] / t['comp']:.2f} | {fmt(r['map_s_per_kf'], '.2f')} | "
            f"{fmt(r['map_cpu_s_per_kf'], '.2f')} | "
            f"{fmt(r['iters_per_kf'], '.1f')} | {r['keyframes']} | {r['submaps']} | "
            f"{fmt(r.get('ate_cm'), '.2f')} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rows", default="full,no-triplane,no-hashgrid,no-oneblob,tsdf")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_mapping"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel (m)")
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument(
        "--eval-only",
        action="store_true",
        help="re-score the meshes of an earlier run of the same rows (e.g. at --points 1000000)",
    )
    ap.add_argument("--room", default="", help="room size WxD[xH] m (default: the seed's)")
    ap.add_argument("--speed", type=float, default=0.0, help="mean camera travel cm a frame")
    ap.add_argument("--sweep", action="store_true", help="room size x camera speed sweep")
    ap.add_argument("--speeds", default="0.5,2,5", help="sweep: cm a frame")
    ap.add_argument("--rooms", default="4,7,10", help="sweep: room widths (m)")
    ap.add_argument("--tracker", action="store_true", help="sweep: also run with the tracker")
    ap.add_argument(
        "--tracker-only", action="store_true", help="sweep: only the tracker rows (beside TSDF)"
    )
    args = ap.parse_args()
    if args.sweep:
        sweep(args)
        return

    from mcnd.data import open_sequence
    from mcnd.eval.recon import evaluate_mesh

    scene = ensure_scene(args.work, args.frames, args.seed, parse_room(args.room), args.speed)
    seq = open_sequence(scene / "agent1")
    cams = (seq.intrinsics, seq.gt_poses())
    rows = []
    for name in [r.strip() for r in args.rows.split(",") if r.strip()]:
        out = args.work / f"run_{scene.name}_{args.preset}_{name}"
        if args.eval_only:
            r = json.loads((out / "bench.json").read_text())
            r["mesh"] = out / "mesh.ply"
            label = r["label"]
        elif name == "tsdf":
            r = run_tsdf(seq, args.voxel, out)
            label = f"Open3D TSDF {args.voxel * 100:.0f} cm"
        elif name == "o3d-slam":
            r = run_tsdf(seq, args.voxel, out, odometry=True)
            label = f"Open3D odometry+TSDF {args.voxel * 100:.0f} cm"
        elif name == "slam":
            r = run_mcnd(seq, args.preset, args.overrides, out, gt_poses=False)
            label = f"mcnd {args.preset} tracker"
        elif name in ABLATIONS:
            r = run_mcnd(seq, args.preset, ABLATIONS[name] + args.overrides, out)
            label = f"mcnd {args.preset}" + ("" if name == "full" else f" {name}")
        else:
            raise SystemExit(
                f"unknown row {name!r}; known: {', '.join([*ABLATIONS, 'tsdf', 'slam', 'o3d-slam'])}"
            )
        m = evaluate_mesh(r["mesh"], scene / "mesh.ply", points=args.points, cameras=cams)
        r.update(
            name=name,
            label=label,
            acc=m.accuracy_cm,
            comp=m.completion_cm,
            ratio=m.completion_ratio_pct,
        )
        rows.append(r)
        if not args.eval_only:
            (out / "bench.json").write_text(json.dumps({k: v for k, v in r.items() if k != "mesh"}))
        print(
            f"{label}: {json.dumps({k: v for k, v in r.items() if k != 'mesh'}, default=str)}",
            flush=True,
        )

    print(
        f"\nsynthetic room, {args.frames} frames 320x240, GT poses unless a row tracks; mesh "
        f"metrics at {args.points} points, culled; frames preloaded (reading not timed)"
    )
    hdr = (
        f"| {'method':<28} | Acc cm | Comp cm | Comp % | PSNR dB | ATE cm | s/frame | "
        "CPU s/frame | map s/KF (cpu s) | KFs | map MB |"
    )
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")
    for r in rows:
        print(
            f"| {r['label']:<28} | {r['acc']:6.2f} | {r['comp']:7.2f} | {r['ratio']:6.2f} | "
            f"{fmt(r['psnr_db'], '7.2f'):>7} | {fmt(r.get('ate_cm'), '6.2f'):>6} | "
            f"{r['time_per_frame_s']:7.3f} | {fmt(r.get('cpu_per_frame_s'), '11.3f'):>11} | "
            f"{fmt(r['map_s_per_kf'], '6.2f'):>6} ({fmt(r['map_cpu_s_per_kf'], '5.2f'):>5})   | "
            f"{fmt(r['keyframes'], 'd'):>3} | {r['map_mb']:6.2f} |"
        )
    by = {r["name"]: r for r in rows}
    for a, b in (("slam", "o3d-slam"), ("full", "tsdf")):
        if a in by and b in by:
            ra, rb = by[a], by[b]
            print(
                f"{ra['label']} / {rb['label']}: time a frame {ra['time_per_frame_s'] / rb['time_per_frame_s']:.1f}x, "
                f"Acc {ra['acc'] / rb['acc']:.2f}x, Comp {ra['comp'] / rb['comp']:.2f}x"
            )


if __name__ == "__main__":
    main()
