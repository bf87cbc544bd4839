"""frame_problem / usable_frames: which frames SLAM cannot use, and one line for each."""

from __future__ import annotations

import numpy as np

from mcnd.data.frames import SkipCount, frame_problem, usable_frames
from mcnd.errors import InputError
from mcnd.types import Frame


def frame(i=0, rgb=None, depth=None) -> Frame:
    rng = np.random.default_rng(i)
    if rgb is None:
        rgb = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
    if depth is None:
        depth = rng.uniform(0.5, 3.0, (12, 16)).astype(np.float32)
    return Frame(index=i, timestamp=i / 30, rgb=rgb, depth=depth, pose=None)


def test_frame_problems():
    assert frame_problem(frame()) is None
    holes = frame().depth.copy()
    holes[2:8, 2:10] = 0  # a quarter of the image: still usable
    assert frame_problem(frame(depth=holes)) is None
    assert "0.0% of the depth" in frame_problem(frame(depth=np.zeros((12, 16), np.float32))).what
    sparse = np.zeros((12, 16), np.float32)
    sparse[0, :5] = 1.0  # 2.6 %
    assert "2.6%" in frame_problem(frame(depth=sparse)).what
    nan = frame().depth.copy()
    nan[3, 3] = np.nan
    assert "non-finite" in frame_problem(frame(depth=nan)).what
    assert "blank (every pixel 0)" in frame_problem(frame(rgb=np.zeros((12, 16, 3), np.uint8))).what
    white = np.full((12, 16, 3), 255, np.uint8)
    assert "blank (every pixel 255)" in frame_problem(frame(rgb=white)).what


class Seq:
    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)

    def frame(self, i):
        f = self.frames[i]
        if isinstance(f, Exception):
            raise f
        return f


def test_usable_frames_skips_and_warns_once_each():
    bad_depth = frame(2, depth=np.zeros((12, 16), np.float32))
    frames = [frame(0), InputError("depth000001.png", "cannot be decoded"), bad_depth, frame(3)]
    lines, skipped = [], SkipCount()
    got = [i for i, _ in usable_frames(Seq(frames), lines.append, skipped)]
    assert got == [0, 3]
    assert lines == [
        "frame 1: skipped: depth000001.png: cannot be decoded",
        "frame 2: skipped: only 0.0% of the depth pixels are valid (need 5%)",
    ]
    assert (skipped.unreadable, skipped.unusable, skipped.total) == (1, 1, 2)
