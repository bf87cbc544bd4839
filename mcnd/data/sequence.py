"""The one Sequence interface every RGB-D loader implements."""

from __future__ import annotations

import abc
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mcnd.types import Frame, Intrinsics


class Sequence(abc.ABC):
    """A lazy RGB-D sequence: frames are read from disk when asked for.

    Attributes: `path` (its folder), `layout` (replica, tum, scannet),
    `intrinsics` (of the frames as returned, after any resize), `depth_scale`
    (raw depth units per metre in the files).
    """

    path: Path
    layout: str
    intrinsics: Intrinsics
    depth_scale: float

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def frame(self, i: int) -> Frame:
        """Frame i (0-based, after stride/max-frames): rgb uint8 HxWx3, depth float32 m."""

    @property
    @abc.abstractmethod
    def has_gt_poses(self) -> bool: ...

    def gt_poses(self) -> list[np.ndarray | None]:
        """GT camera-to-world poses of every frame (None where missing)."""
        return [self.frame(i).pose for i in range(len(self))]

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)
