"""Options shared by the commands: the loader options of every command that reads an
RGB-D sequence, and the configuration options (--preset, --config, --set) of those
that run SLAM.

Use in a command:

    from cli.options import CameraOpt, LayoutOpt, LoaderOptions, MaxFramesOpt, ResizeOpt, StrideOpt

    def info(seq: Path, layout: LayoutOpt = None, stride: StrideOpt = 1,
             max_frames: MaxFramesOpt = None, resize: ResizeOpt = None,
             camera: CameraOpt = None):
        sequence = LoaderOptions(layout, stride, max_frames, resize, camera).open(seq)

Values are validated in `LoaderOptions` (InputError -> one line, exit 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from mcnd.data.sequence import Sequence

_PANEL = "Sequence loading"

LayoutOpt = Annotated[
    str | None,
    typer.Option(
        "--layout",
        help="Force the dataset layout: replica, tum or scannet (default: detected).",
        rich_help_panel=_PANEL,
    ),
]
StrideOpt = Annotated[
    int,
    typer.Option("--stride", help="Use every N-th frame.", rich_help_panel=_PANEL),
]
MaxFramesOpt = Annotated[
    int | None,
    typer.Option(
        "--max-frames", help="Use at most N frames (after --stride).", rich_help_panel=_PANEL
    ),
]
ResizeOpt = Annotated[
    str | None,
    typer.Option(
        "--resize",
        metavar="WxH",
        help="Resize frames to WxH (e.g. 320x240); intrinsics are scaled to match.",
        rich_help_panel=_PANEL,
    ),
]
CameraOpt = Annotated[
    Path | None,
    typer.Option(
        "--camera",
        metavar="FILE",
        help="cam.json overriding the intrinsics (and depth scale, when it gives one).",
        rich_help_panel=_PANEL,
    ),
]


_CFG = "Configuration"

PresetOpt = Annotated[
    str | None,
    typer.Option(
        "--preset", help="Config preset: cpu (default), paper or gpu.", rich_help_panel=_CFG
    ),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", metavar="FILE", help="TOML config file.", rich_help_panel=_CFG),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="SECTION.KEY=VALUE",
        help="Override one config key (repeatable), e.g. mapping.iters=20.",
        rich_help_panel=_CFG,
    ),
]


@dataclass(frozen=True)
class LoaderOptions:
    """The loader options as typed on the command line; `.open(path)` applies them."""

    layout: str | None = None
    stride: int = 1
    max_frames: int | None = None
    resize: str | None = None
    camera: Path | None = None

    def resize_wh(self) -> tuple[int, int] | None:
        """--resize as (W, H), or None; InputError on a bad spec."""
        from mcnd.data.camera import parse_size

        return None if self.resize is None else parse_size(self.resize, "--resize")

    def open(self, path: str | Path) -> Sequence:
        """The sequence at `path` with these options (InputError on bad input)."""
        from mcnd.data import open_sequence

        return open_sequence(
            path,
            self.layout,
            stride=self.stride,
            max_frames=self.max_frames,
            resize=self.resize_wh(),
            camera=self.camera,
        )


_VIEW = "Live view"

ViewerOpt = Annotated[
    str | None,
    typer.Option(
        "--viewer",
        help="Stream to a live viewer: rerun (pip install 'mcnd[viewer]').",
        rich_help_panel=_VIEW,
    ),
]
ViewerAddrOpt = Annotated[
    str | None,
    typer.Option(
        "--viewer-addr",
        metavar="URL",
        help="The Rerun viewer to stream to (default: a local `rerun`).",
        rich_help_panel=_VIEW,
    ),
]
RrdOpt = Annotated[
    Path | None,
    typer.Option(
        "--rrd",
        metavar="FILE",
        help="Save the live view as a Rerun recording (open it with `rerun FILE`).",
        rich_help_panel=_VIEW,
    ),
]
ViewerImagesOpt = Annotated[
    int,
    typer.Option(
        "--viewer-images",
        metavar="N",
        help="Log RGB and depth every N frames (0: none).",
        rich_help_panel=_VIEW,
    ),
]
ViewerMeshOpt = Annotated[
    int,
    typer.Option(
        "--viewer-mesh-every",
        metavar="N",
        help="A coarse mesh snapshot every N mapped keyframes (0: the final mesh only; "
        "each snapshot costs SLAM time).",
        rich_help_panel=_VIEW,
    ),
]
