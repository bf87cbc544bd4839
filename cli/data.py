"""Dataset commands: `mcnd info`, `mcnd split`, `mcnd convert`."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from cli.options import CameraOpt, LayoutOpt, LoaderOptions, MaxFramesOpt, ResizeOpt, StrideOpt

SeqArg = Annotated[Path, typer.Argument(help="Sequence folder (Replica, TUM or ScanNet layout).")]
OutArg = Annotated[Path, typer.Argument(help="Output folder.")]


class Target(StrEnum):
    tum = "tum"
    replica = "replica"


def describe(seq) -> dict:
    """What `mcnd info` reports about a sequence, as plain JSON-able values."""
    poses = seq.gt_poses()
    intr = seq.intrinsics
    out = {
        "path": str(seq.path),
        "layout": seq.layout,
        "frames": len(seq),
        "width": intr.width,
        "height": intr.height,
        "intrinsics": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy},
        "depth_scale": seq.depth_scale,
        "gt_poses": sum(p is not None for p in poses),
    }
    if hasattr(seq, "timestamps") and len(seq):
        t = seq.timestamps()
        out["duration_s"] = float(t[-1] - t[0])
    return out


def info(
    seq: SeqArg,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    camera: CameraOpt = None,
) -> None:
    """Describe a sequence: layout, frames, resolution, intrinsics, depth scale, GT poses."""
    sequence = LoaderOptions(layout, stride, max_frames, resize, camera).open(seq)
    sequence.frame(0)  # the first frame decodes and matches the camera, or InputError
    d = describe(sequence)
    if as_json:
        print(json.dumps(d, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    k = d["intrinsics"]
    table = Table(title=str(seq), show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    table.add_row("layout", d["layout"])
    table.add_row("frames", str(d["frames"]))
    table.add_row("resolution", f"{d['width']}x{d['height']}")
    table.add_row(
        "intrinsics", f"fx={k['fx']:.3f} fy={k['fy']:.3f} cx={k['cx']:.3f} cy={k['cy']:.3f}"
    )
    table.add_row("depth scale", f"{d['depth_scale']:g} units/m")
    gt = d["gt_poses"]
    table.add_row("GT poses", f"{gt} of {d['frames']}" if gt else "none")
    if "duration_s" in d:
        table.add_row("duration", f"{d['duration_s']:.2f} s")
    Console().print(table)


def split(
    seq: SeqArg,
    out: OutArg,
    agents: Annotated[int, typer.Option("--agents", help="Number of agent sequences.")],
    overlap: Annotated[
        float,
        typer.Option("--overlap", help="Extension of each segment into its neighbours, x length."),
    ] = 0.2,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    camera: CameraOpt = None,
) -> None:
    """Cut a sequence into N overlapping agent sequences: OUT/agent1..N (Replica layout)."""
    from mcnd.data.split import split_ranges, split_sequence

    sequence = LoaderOptions(layout, stride, max_frames, resize, camera).open(seq)
    split_ranges(len(sequence), agents, overlap)  # validate before writing anything
    for s in split_sequence(sequence, out, agents, overlap):
        print(f"{out / s.name}: frames {s.start}..{s.stop - 1} ({len(s)})")


def convert(
    seq: SeqArg,
    out: OutArg,
    to: Annotated[Target, typer.Option("--to", help="Layout to write.")] = Target.tum,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    camera: CameraOpt = None,
) -> None:
    """Write a sequence in another layout (TUM RGB-D or Replica), with cam.json."""
    sequence = LoaderOptions(layout, stride, max_frames, resize, camera).open(seq)
    if to == Target.tum:
        from mcnd.data.tum import write_tum_sequence

        write_tum_sequence(sequence, out)
    else:
        from mcnd.data.replica import write_replica_sequence

        write_replica_sequence(sequence, out)
    print(f"{out}: {len(sequence)} frames in the {to.value} layout")


def register(app: typer.Typer) -> None:
    app.command()(info)
    app.command()(split)
    app.command()(convert)
