"""Mapping benchmark: mcnd's mapper vs Open3D TSDF fusion on a synthetic room, GT poses.

    .venv/bin/python bench/mapping.py [--frames 300] [--rows full,no-triplane,no-hashgrid,no-oneblob,tsdf]
                                      [--preset cpu] [--set mapping.iters=10 ...] [--work /tmp/mcnd_bench_mapping]

Generates (once, cached under --work) a 1-agent room at 320x240 with mcnd's
synth, maps it with each row's settings, and scores every mesh with
mcnd.eval.recon (200k points, both meshes culled to what the GT cameras saw):
Accuracy, Completion (cm), Completion ratio (< 5 cm), PSNR on training views
(mcnd rows), time per frame, mapping time per keyframe, map size.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ABLATIONS = {
    "full": [],
    "no-triplane": ["field.use_triplane=false"],
    "no-hashgrid": ["field.use_hashgrid=false"],
    "no-oneblob": ["field.use_oneblob=false"],
}


def ensure_scene(work: Path, frames: int, seed: int) -> Path:
    from mcnd.data.synth import SynthSpec, generate

    d = work / f"room_{frames}f_seed{seed}"
    if not (d / "mesh.ply").exists():
        generate(
            d, SynthSpec(agents=1, frames=frames, scene="room", width=320, height=240, seed=seed)
        )
    return d


def run_mcnd(seq, preset: str, overrides: list[str], out: Path) -> dict:
    import torch

    from mcnd.agent.pipeline import Pipeline, make_pose_source
    from mcnd.config import load_config, save_config

    cfg = load_config(preset, None, overrides)
    if cfg.mapping.threads:
        torch.set_num_threads(cfg.mapping.threads)
    torch.manual_seed(0)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.toml")
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    t0 = time.perf_counter()
    for i in range(len(seq)):
        pipe.step(seq.frame(i))
    wall = time.perf_counter() - t0
    pipe.write_outputs(out)
    rep = json.loads((out / "report.json").read_text())
    return {
        "time_per_frame_s": wall / len(seq),
        "map_s_per_kf": rep["map_time_per_keyframe_s_excluding_first"],
        "map_cpu_s_per_kf": rep["map_cpu_time_per_keyframe_s_excluding_first"],
        "keyframes": rep["keyframes"],
        "map_mb": rep["map_size_mb"],
        "psnr_db": rep.get("psnr_db"),
        "mesh": out / "mesh.ply",
    }


def run_tsdf(seq, voxel: float, out: Path) -> dict:
    import open3d as o3d

    intr = seq.intrinsics
    cam = o3d.camera.PinholeCameraIntrinsic(
        intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy
    )
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel,
        sdf_trunc=4 * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
    )
    t0 = time.perf_counter()
    for i in range(len(seq)):
        f = seq.frame(i)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(f.rgb)),
            o3d.geometry.Image(np.ascontiguousarray(f.depth, np.float32)),
            depth_scale=1.0,
            depth_trunc=8.0,
            convert_rgb_to_intensity=False,
        )
        vol.integrate(rgbd, cam, np.linalg.inv(f.pose))
    wall = time.perf_counter() - t0
    mesh = vol.extract_triangle_mesh()
    out.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    n_vox = len(vol.extract_voxel_point_cloud().points)
    return {
        "time_per_frame_s": wall / len(seq),
        "map_s_per_kf": None,
        "map_cpu_s_per_kf": None,
        "keyframes": None,
        "map_mb": n_vox
        * (4 + 4 + 3)
        / 1e6,  # tsdf + weight + rgb8 per observed voxel (lower bound)
        "psnr_db": None,
        "mesh": out / "mesh.ply",
    }


def fmt(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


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
    args = ap.parse_args()

    from mcnd.data import open_sequence
    from mcnd.eval.recon import evaluate_mesh

    scene = ensure_scene(args.work, args.frames, args.seed)
    seq = open_sequence(scene / "agent1")
    cams = (seq.intrinsics, seq.gt_poses())
    rows = []
    for name in [r.strip() for r in args.rows.split(",") if r.strip()]:
        out = args.work / f"run_{args.frames}f_{args.preset}_{name}"
        if args.eval_only:
            r = json.loads((out / "bench.json").read_text())
            r["mesh"] = out / "mesh.ply"
            label = r["label"]
        elif name == "tsdf":
            r = run_tsdf(seq, args.voxel, out)
            label = f"Open3D TSDF {args.voxel * 100:.0f} cm"
        elif name in ABLATIONS:
            r = run_mcnd(seq, args.preset, ABLATIONS[name] + args.overrides, out)
            label = f"mcnd {args.preset}" + ("" if name == "full" else f" {name}")
        else:
            raise SystemExit(f"unknown row {name!r}; known: {', '.join([*ABLATIONS, 'tsdf'])}")
        m = evaluate_mesh(r["mesh"], scene / "mesh.ply", points=args.points, cameras=cams)
        r.update(label=label, acc=m.accuracy_cm, comp=m.completion_cm, ratio=m.completion_ratio_pct)
        rows.append(r)
        if not args.eval_only:
            (out / "bench.json").write_text(json.dumps({k: v for k, v in r.items() if k != "mesh"}))
        print(
            f"{label}: {json.dumps({k: v for k, v in r.items() if k != 'mesh'}, default=str)}",
            flush=True,
        )

    print(
        f"\nsynthetic room, {args.frames} frames 320x240, GT poses; mesh metrics at {args.points} points, culled"
    )
    hdr = f"| {'method':<26} | Acc cm | Comp cm | Comp % | PSNR dB | s/frame | map s/KF (cpu s) | KFs | map MB |"
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")
    for r in rows:
        print(
            f"| {r['label']:<26} | {r['acc']:6.2f} | {r['comp']:7.2f} | {r['ratio']:6.2f} | "
            f"{fmt(r['psnr_db'], '7.2f'):>7} | {r['time_per_frame_s']:7.3f} | "
            f"{fmt(r['map_s_per_kf'], '6.2f'):>6} ({fmt(r['map_cpu_s_per_kf'], '5.2f'):>5})   | "
            f"{fmt(r['keyframes'], 'd'):>3} | {r['map_mb']:6.2f} |"
        )


if __name__ == "__main__":
    main()
