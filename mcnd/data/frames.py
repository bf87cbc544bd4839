"""Bad sensor data in the middle of a sequence: found before SLAM sees it, skipped, said once.

A live camera and a copied data set both give bad frames: a PNG cut short
by a full disk, a frame with no depth (a sensor glitch), an all-black
colour image (an exposure glitch). Stopping the run there would lose what
was mapped so far. `usable_frames(seq, warn)` yields the frames SLAM can
use and calls `warn` with one line naming each one it skips:

- a file that cannot be read or decoded (the loader's InputError);
- `frame_problem`: depth with too few valid pixels (`min_valid_depth`,
  default 5 % of the image), non-finite depth, or a colour image of one
  value everywhere (all black, all white: nothing to track on).

Depth holes (zeroed patches) are not a problem: depth 0 is "invalid" for
every consumer, and the frame is tracked and mapped on what is valid.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from mcnd.data.sequence import Sequence
from mcnd.errors import InputError
from mcnd.types import Frame

MIN_VALID_DEPTH = 0.05


@dataclass(frozen=True)
class FrameProblem:
    """Why SLAM cannot use a frame: `what`, in a few words, and which image (depth or rgb)."""

    what: str
    image: str


def frame_problem(frame: Frame, min_valid_depth: float = MIN_VALID_DEPTH) -> FrameProblem | None:
    """Why SLAM cannot use this frame; None when it can.

    frame.rgb (H, W, 3) uint8, frame.depth (H, W) float32 metres (0 = invalid).
    """
    depth = np.asarray(frame.depth)
    if not np.all(np.isfinite(depth)):
        return FrameProblem("depth has non-finite values", "depth")
    valid = float(np.count_nonzero(depth > 0)) / max(depth.size, 1)
    if valid < min_valid_depth:
        what = f"only {valid:.1%} of the depth pixels are valid (need {min_valid_depth:.0%})"
        return FrameProblem(what, "depth")
    rgb = np.asarray(frame.rgb)
    if rgb.size and int(rgb.max()) == int(rgb.min()):
        return FrameProblem(f"the colour image is blank (every pixel {int(rgb.max())})", "rgb")
    return None


@dataclass
class SkipCount:
    """Frames skipped by `usable_frames`, by kind."""

    unreadable: int = 0
    unusable: int = 0

    @property
    def total(self) -> int:
        return self.unreadable + self.unusable


def usable_frames(
    seq: Sequence,
    warn: Callable[[str], None],
    skipped: SkipCount | None = None,
    min_valid_depth: float = MIN_VALID_DEPTH,
    start: int = 0,
) -> Iterator[tuple[int, Frame]]:
    """(i, frame) for every frame i >= start of seq that SLAM can use (frames before
    `start` are not read); one `warn` line per skipped one."""
    for i in range(start, len(seq)):
        try:
            frame = seq.frame(i)
        except InputError as e:
            if skipped is not None:
                skipped.unreadable += 1
            warn(f"frame {i}: skipped: {e}")
            continue
        why = frame_problem(frame, min_valid_depth)
        if why is not None:
            if skipped is not None:
                skipped.unusable += 1
            warn(f"frame {i}{_where(seq, i, why.image)}: skipped: {why.what}")
            continue
        yield i, frame


def _where(seq: Sequence, i: int, image: str) -> str:
    """' (<file>)' of frame i's depth or rgb image where the sequence has files."""
    files = getattr(seq, "files", None)
    return f" ({getattr(files(i), image)})" if callable(files) else ""
