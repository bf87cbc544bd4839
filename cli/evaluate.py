"""`mcnd eval traj|mesh|render`: trajectory, reconstruction and rendering metrics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

eval_app = typer.Typer(
    help="Evaluate trajectories (ATE), meshes (Acc/Comp) and renderings (PSNR/SSIM/depth L1).",
    no_args_is_help=True,
)

JsonOpt = Annotated[
    Path | None, typer.Option("--json", metavar="OUT", help="Also write the results as JSON.")
]


def _write_json(path: Path | None, obj: dict) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj, indent=2) + "\n")


def _table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for i, c in enumerate(columns):
        if i == 0:
            t.add_column(c, justify="left", overflow="fold")
        else:
            t.add_column(c, justify="right", no_wrap=True)
    for r in rows:
        t.add_row(*r)
    Console().print(t)


@eval_app.command("traj")
def traj(
    files: Annotated[
        list[Path],
        typer.Argument(
            metavar="EST GT [EST2 GT2 ...]",
            help="Pairs of trajectories (TUM or 16 numbers a line; "
            "a folder means its traj.txt). "
            "With several pairs, each agent's ATE and the global ATE (one alignment for all).",
        ),
    ],
    align: Annotated[str, typer.Option("--align", help="se3, sim3, origin or none.")] = "se3",
    plot: Annotated[
        Path | None, typer.Option("--plot", metavar="PNG", help="Top-view plot of the tracks.")
    ] = None,
    max_dt: Annotated[
        float, typer.Option("--max-dt", help="Timestamp association tolerance (s).")
    ] = 0.02,
    fps: Annotated[
        float,
        typer.Option(
            "--fps",
            help="When only one file has timestamps and the lengths differ, the other's "
            "pose i is stamped i/fps (0: never).",
        ),
    ] = 30.0,
    json_out: JsonOpt = None,
) -> None:
    """ATE (cm) of estimated trajectories against ground truth."""
    from mcnd.errors import InputError
    from mcnd.eval.trajectory import ALIGNMENTS, global_ate, read_trajectory

    if len(files) % 2:
        raise InputError("trajectories", f"give EST GT pairs, got {len(files)} files")
    if align not in ALIGNMENTS:
        raise InputError("--align", f"unknown alignment {align!r} (known: {', '.join(ALIGNMENTS)})")
    trajs = [read_trajectory(p) for p in files]
    ests, gts = trajs[0::2], trajs[1::2]
    total, per = global_ate(ests, gts, align, max_dt, fps or None)
    rows, out = [], {"align": align, "agents": []}
    names = [str(p) for p in files[0::2]]
    for k, (name, r) in enumerate(zip(names, per, strict=True)):
        # each agent with its own alignment; the global row aligns all at once
        own = global_ate([ests[k]], [gts[k]], align, max_dt, fps or None)[0] if len(per) > 1 else r
        rows.append(_ate_row(name, own))
        out["agents"].append({"est": name, **own.to_dict(), "in_global_cm": r.rmse_cm})
    if len(per) > 1:
        rows.append(_ate_row("global (one alignment)", total))
        out["global"] = total.to_dict()
    _table(
        f"ATE, {align} alignment",
        ["trajectory", "RMSE cm", "mean cm", "median cm", "max cm", "poses", "scale"],
        rows,
    )
    if plot is not None:
        from mcnd.eval.plots import plot_trajectories

        labels = [
            p.name if p.is_dir() else (p.parent.name if p.name == "traj.txt" else p.stem)
            for p in files[0::2]
        ]
        if len(set(labels)) < len(labels):
            labels = [f"{i + 1}: {lab}" for i, lab in enumerate(labels)]
        tracks = [
            (lab, r.gt_positions, r.est_positions) for lab, r in zip(labels, per, strict=True)
        ]
        plot_trajectories(plot, tracks, f"ATE RMSE {total.rmse_cm:.2f} cm ({align})")
        print(f"plot: {plot}")
    _write_json(json_out, out)


def _ate_row(name: str, r) -> list[str]:
    return [
        name,
        f"{r.rmse_cm:.3f}",
        f"{r.mean_cm:.3f}",
        f"{r.median_cm:.3f}",
        f"{r.max_cm:.3f}",
        str(r.matched),
        f"{r.scale:.4f}",
    ]


@eval_app.command("mesh")
def mesh(
    files: Annotated[
        list[Path],
        typer.Argument(
            metavar="REC GT", help="Reconstructed and GT meshes (REC may be a point cloud)."
        ),
    ],
    cams: Annotated[
        Path | None,
        typer.Option("--cams", metavar="CAM.JSON", help="GT camera intrinsics, for culling."),
    ] = None,
    traj_files: Annotated[
        list[Path] | None,
        typer.Option(
            "--traj",
            metavar="T",
            help="GT trajectories of the cameras (--traj T1 T2 ... or --traj T1 --traj T2).",
        ),
    ] = None,
    points: Annotated[int, typer.Option("--points", help="Points sampled on each mesh.")] = 200_000,
    stride: Annotated[
        int, typer.Option("--cull-stride", help="Use every N-th camera for culling.")
    ] = 5,
    cull: Annotated[
        str,
        typer.Option(
            "--cull", help="With cameras: cull both meshes to what they saw (both) or GT only (gt)."
        ),
    ] = "both",
    seed: Annotated[int, typer.Option("--seed", help="Sampling seed.")] = 0,
    align: Annotated[
        list[str] | None,
        typer.Option(
            "--align",
            metavar="EST:GT",
            help="Move REC by the SE(3) alignment of estimated onto GT trajectories (the ATE's),"
            " for a map in a SLAM frame; repeat for several agents (one alignment for all).",
        ),
    ] = None,
    json_out: JsonOpt = None,
) -> None:
    """Accuracy, Completion (cm) and Completion ratio (< 5 cm) of a reconstruction."""
    from mcnd.errors import InputError
    from mcnd.eval.recon import evaluate_mesh

    if len(files) < 2:
        raise InputError("mesh", "give REC and GT mesh files")
    rec, gt, extra = files[0], files[1], files[2:]
    trajs = list(traj_files or []) + list(extra)
    if extra and not traj_files:
        raise InputError(extra[0], "unexpected argument (trajectories go after --traj)")
    cameras = None
    if cams is not None or trajs:
        if cams is None or not trajs:
            raise InputError("--cams", "culling needs both --cams and --traj")
        from mcnd.data.camera import read_camera_file
        from mcnd.eval.trajectory import read_trajectory

        intr = read_camera_file(cams).intrinsics
        poses = [T for p in trajs for T in read_trajectory(p).poses]
        cameras = (intr, poses)
    if stride < 1:
        raise InputError("--cull-stride", f"must be positive, got {stride}")
    transform = None
    if align:
        from mcnd.eval.trajectory import global_ate, read_trajectory

        pairs = [a.split(":") for a in align]
        if any(len(p) != 2 or not all(p) for p in pairs):
            raise InputError("--align", "expected EST:GT trajectory files")
        total, _ = global_ate(
            [read_trajectory(e) for e, _ in pairs], [read_trajectory(g) for _, g in pairs], "se3"
        )
        transform = total.transform
    r = evaluate_mesh(
        rec,
        gt,
        points=points,
        cameras=cameras,
        cull_stride=stride,
        cull=cull,
        seed=seed,
        transform=transform,
    )
    what = {"none": "not culled", "gt": "GT culled", "both": "both culled"}[r.culled]
    if r.culled != "none":
        what += f" by {r.cameras} cameras"
    _table(
        f"{rec} vs {gt} ({r.points} points each, {what})",
        ["metric", "value"],
        [
            ["Accuracy (cm)", f"{r.accuracy_cm:.3f}"],
            ["Completion (cm)", f"{r.completion_cm:.3f}"],
            [f"Completion ratio (< {r.threshold_cm:g} cm, %)", f"{r.completion_ratio_pct:.2f}"],
            ["GT / rec points used", f"{r.gt_points} / {r.rec_points}"],
        ],
    )
    _write_json(json_out, {"rec": str(rec), "gt": str(gt), **r.to_dict()})


@eval_app.command("render")
def render(
    pred_dir: Annotated[Path, typer.Argument(help="Predicted frames folder.")],
    gt_dir: Annotated[Path, typer.Argument(help="GT frames folder.")],
    depth_scale: Annotated[
        float | None,
        typer.Option(
            "--depth-scale",
            help="16-bit depth PNG units per metre (default: the folder's cam.json, else 6553.5).",
        ),
    ] = None,
    pred_depth_scale: Annotated[
        float | None,
        typer.Option("--pred-depth-scale", help="Depth scale of PRED_DIR if it differs."),
    ] = None,
    json_out: JsonOpt = None,
) -> None:
    """PSNR, SSIM and depth L1 (cm) of rendered frames against GT frames (matched by name)."""
    from mcnd.eval.render import evaluate_render

    r = evaluate_render(pred_dir, gt_dir, depth_scale, pred_depth_scale)

    def fmt(x, f):
        return "-" if x is None else ("inf" if x == float("inf") else format(x, f))

    _table(
        f"{pred_dir} vs {gt_dir}",
        ["metric", "value", "frames"],
        [
            ["PSNR (dB)", fmt(r.psnr_db, ".2f"), str(r.rgb_frames)],
            ["SSIM", fmt(r.ssim, ".4f"), str(r.rgb_frames)],
            ["depth L1 (cm)", fmt(r.depth_l1_cm, ".3f"), str(r.depth_frames)],
        ],
    )
    _write_json(json_out, {"pred": str(pred_dir), "gt": str(gt_dir), **r.to_dict()})


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")
