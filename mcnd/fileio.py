"""Atomic file writes: readers see the old file or the new one, never half of one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write bytes to path atomically (tmp file in the same folder + os.replace)."""
    write_atomic_with(path, lambda f: f.write(data))


def write_atomic_with(path: str | Path, write: Callable[[BinaryIO], object]) -> None:
    """Atomically write what write(f) writes to the open file f (a tmp file in the same
    folder, fsynced, then os.replace): a writer that streams (torch.save, np.savez) never
    holds the whole file in memory. If write raises, path is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def cache_root() -> Path:
    """Where mcnd keeps what it can rebuild (compiled kernels, the descriptor model):
    $MCND_CACHE, default ~/.cache/mcnd. Nothing in it is needed for correctness."""
    return Path(os.environ.get("MCND_CACHE") or Path.home() / ".cache" / "mcnd")
