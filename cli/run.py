"""`mcnd run`: map one RGB-D sequence with one agent and write its run folder."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from cli.options import (
    CameraOpt,
    ConfigOpt,
    LayoutOpt,
    LoaderOptions,
    MaxFramesOpt,
    PresetOpt,
    ResizeOpt,
    RrdOpt,
    SetOpt,
    StrideOpt,
    ViewerAddrOpt,
    ViewerImagesOpt,
    ViewerMeshOpt,
    ViewerOpt,
)
from mcnd.errors import InputError


def run(
    data: Annotated[Path, typer.Option("--data", help="RGB-D sequence folder.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder to write.")],
    gt_poses: Annotated[
        bool, typer.Option("--gt-poses", help="Map with the sequence's GT poses (no tracking).")
    ] = False,
    init: Annotated[
        str | None,
        typer.Option(
            "--init",
            help="First camera pose: identity (the camera is its own origin) or gt (the "
            "first frame's GT pose, to compare in the GT frame without alignment); "
            "default: tracking.init (identity).",
        ),
    ] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    threads: Annotated[
        int | None,
        typer.Option("--threads", help="torch CPU threads (default: mapping.threads)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    camera: CameraOpt = None,
    viewer: ViewerOpt = None,
    viewer_addr: ViewerAddrOpt = None,
    rrd: RrdOpt = None,
    viewer_images: ViewerImagesOpt = 10,
    viewer_mesh_every: ViewerMeshOpt = 0,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue from OUT/resume/state.pt (written every agent.resume_every_s):"
            " the same command line plus --resume.",
        ),
    ] = False,
) -> None:
    """Track (or take GT poses), map into the hybrid neural field, write mesh and report."""
    import json
    import time

    from mcnd.config import load_config, save_config
    from mcnd.viz.rerun_view import check_view_flags, open_view

    cfg = load_config(preset, config, set_ or [])
    check_view_flags(viewer, rrd, viewer_addr, viewer_images)
    if init is not None:
        if init not in ("identity", "gt"):
            raise InputError("--init", f"must be identity or gt, got {init!r}")
        cfg.tracking.init = init
    seq = LoaderOptions(layout, stride, max_frames, resize, camera).open(data)
    if gt_poses and not seq.has_gt_poses:
        raise InputError(data, "--gt-poses given but the sequence has no GT poses")
    if cfg.tracking.init == "gt" and not gt_poses and not seq.has_gt_poses:
        raise InputError(data, "--init gt given but the sequence has no GT poses")

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from mcnd.agent.checkpoint import ResumeWriter, load_resume, restoring
    from mcnd.agent.pipeline import Pipeline, make_pose_source, setup_torch
    from mcnd.data.frames import SkipCount, usable_frames
    from mcnd.fileio import make_dirs

    if threads is not None:
        setup_torch(threads, where="--threads")
    else:
        setup_torch(cfg.mapping.threads)
    make_dirs(out)
    save_config(cfg, out / "config.toml")
    source = make_pose_source(cfg, seq.intrinsics, gt_poses)
    pipe = Pipeline.from_config(cfg, seq.intrinsics, source)
    ag = cfg.agent
    writer = ResumeWriter(
        out / "resume" / "state.pt", ag.resume_every_s, 0, len(seq), ag.resume_max_share
    )
    start = 0
    if resume:
        state = load_resume(writer.path, 0, len(seq))
        with restoring(writer.path):
            pipe.restore(state["pipeline"])
        start = writer.saved_at = state["next_frame"]
    else:  # a fresh run: never resume into an earlier run's state later
        writer.path.unlink(missing_ok=True)
    view = open_view(viewer, 0, rrd, viewer_addr, viewer_images)
    if view is not None:
        from mcnd.viz.rerun_view import log_step
    mapped = 0
    t0 = time.perf_counter()
    loss = None
    skipped = SkipCount()
    interrupted = False
    with Progress(
        TextColumn("mapping"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[fps]:.2f} frames/s  loss {task.fields[loss]}"),
        TimeElapsedColumn(),
        disable=quiet,
    ) as bar:
        task = bar.add_task("run", total=len(seq), fps=0.0, loss="-", completed=start)
        # a bad frame (unreadable file, no valid depth, blank colour) is one warning and
        # skipped; Ctrl-C stops here and the frames done are still written
        try:
            for i, frame in usable_frames(seq, _warn, skipped, start=start):
                r = pipe.step(frame)
                if writer.due(i + 1):
                    writer.save(i + 1, pipeline=pipe.snapshot())
                if view is not None:
                    log_step(view, frame, r, seq.intrinsics.K)
                    mapped += r.map_iters > 0
                    if viewer_mesh_every and r.map_iters and mapped % viewer_mesh_every == 0:
                        view.mesh(r.index, pipe.extract_mesh(voxel=0.05))
                if r.loss is not None:
                    loss = r.loss
                el = time.perf_counter() - t0
                bar.update(
                    task,
                    completed=i + 1,
                    fps=(i + 1 - start) / max(el, 1e-9),
                    loss=f"{loss:.4f}" if loss is not None else "-",
                )
        except KeyboardInterrupt:
            interrupted = True
            _warn(f"interrupted after {len(pipe.steps)} frames: writing what was done")
    if not pipe.steps:
        raise InputError(data, f"no usable frame: all {len(seq)} frames were skipped")
    if not interrupted:
        pipe.final_refine()  # mapping.final_iters over all keyframes (0: none)
    pipe.write_outputs(out)
    if skipped.total:
        from mcnd.agent.checkpoint import save_json_atomic

        rep = json.loads((out / "report.json").read_text())
        rep["frames_skipped"] = {"unreadable": skipped.unreadable, "unusable": skipped.unusable}
        save_json_atomic(out / "report.json", rep)
    rep = json.loads((out / "report.json").read_text())
    if view is not None:
        view.mesh_file(len(seq), out / "mesh.ply")
        view.close()
        print(
            f"view: {rrd or viewer_addr or 'rerun'} ({view.logged} events, {view.dropped} dropped)"
        )
    print(
        f"{out}: {rep['frames']} frames, {rep['keyframes']} keyframes, "
        f"map {rep['map_size_mb']:.2f} MB, {rep['map_time_per_keyframe_s']:.2f} s/keyframe, "
        f"PSNR {rep.get('psnr_db') or float('nan'):.2f} dB, mesh {rep['mesh_vertices']} vertices"
        + (f", {skipped.total} frames skipped" if skipped.total else "")
    )
    if interrupted:
        raise typer.Exit(130)


def _warn(line: str) -> None:
    print(f"warning: {line}", file=sys.stderr)


def register(app: typer.Typer) -> None:
    app.command()(run)
