"""RGB-D datasets behind one lazy Sequence interface.

`open_sequence(path)` detects the layout (replica, tum, scannet) or takes it
forced, and applies the options every loader shares: stride, max_frames,
resize (W, H; intrinsics scaled), camera (a cam.json overriding intrinsics
and, when it gives one, the depth scale).
"""

from __future__ import annotations

from pathlib import Path

from mcnd.data.sequence import Sequence
from mcnd.errors import InputError

LAYOUTS = ("replica", "tum", "scannet")

__all__ = ["LAYOUTS", "Sequence", "detect_layout", "open_sequence"]


def detect_layout(path: str | Path) -> str:
    """The layout of a sequence folder: replica, tum or scannet; InputError when none fits."""
    from mcnd.data.replica import is_replica
    from mcnd.data.scannet import is_scannet
    from mcnd.data.tum import is_tum

    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if not path.is_dir():
        raise InputError(path, "a sequence is a folder, this is a file")
    tests = (("replica", is_replica), ("tum", is_tum), ("scannet", is_scannet))
    found = [name for name, test in tests if test(path)]
    if len(found) == 1:
        return found[0]
    if found:
        raise InputError(
            path, f"matches several layouts ({', '.join(found)}); pick one with --layout"
        )
    inside = sorted(d.name for d in path.iterdir() if d.is_dir() and any(t(d) for _, t in tests))
    hint = f"; sequences inside it: {', '.join(inside[:5])}" if inside else ""
    raise InputError(
        path,
        "unknown layout: expected results/ + traj.txt (replica), rgb.txt + depth.txt (tum), "
        f"or color/ depth/ pose/ intrinsic/ (scannet){hint}",
    )


def open_sequence(
    path: str | Path,
    layout: str | None = None,
    *,
    stride: int = 1,
    max_frames: int | None = None,
    resize: tuple[int, int] | None = None,
    camera: str | Path | None = None,
) -> Sequence:
    """Open an RGB-D sequence folder; files are checked here, images read lazily by frame(i)."""
    path = Path(path)
    if layout is None:
        layout = detect_layout(path)
    elif layout not in LAYOUTS:
        raise InputError("--layout", f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    elif not path.is_dir():
        raise InputError(path, "no such folder")
    opts = dict(stride=stride, max_frames=max_frames, resize=resize, camera=camera)
    if layout == "replica":
        from mcnd.data.replica import open_replica

        return open_replica(path, **opts)
    if layout == "tum":
        from mcnd.data.tum import open_tum

        return open_tum(path, **opts)
    from mcnd.data.scannet import open_scannet

    return open_scannet(path, **opts)
