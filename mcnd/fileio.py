"""Atomic file writes: readers see the old file or the new one, never half of one, and the
new one survives a power cut once the call returns (the file and its folder are fsynced)."""

from __future__ import annotations

import errno
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write bytes to path atomically (tmp file in the same folder + os.replace)."""
    write_atomic_with(path, lambda f: f.write(data))


def write_atomic_with(path: str | Path, write: Callable[[BinaryIO], object]) -> None:
    """Atomically write what write(f) writes to the open file f (a tmp file in the same
    folder, fsynced, os.replace'd over path, then the folder fsynced so the rename itself is
    on disk): a writer that streams (torch.save, np.savez) never holds the whole file in
    memory. If write raises, path is left as it was. The file's mode is what open() would
    give it (0o666 less the umask), not mkstemp's 0o600."""
    path = Path(path)
    make_dirs(path.parent)
    fd, tmp = _new_tmp(path)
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
    fsync_dir(path.parent)


def _new_tmp(path: Path) -> tuple[int, str]:
    """A new hidden file beside path, created exclusively (as mkstemp) with mode 0o666 so
    that the umask applies."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    flags |= getattr(os, "O_BINARY", 0)
    while True:
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue


def make_dirs(folder: str | Path) -> Path:
    """mkdir -p that lasts: each folder it creates (parents first) is fsynced into its
    parent, so that a new run folder's own entry survives a power cut, not only the files
    written into it. A folder that exists already costs one stat and no fsync. As
    Path.mkdir(parents=True, exist_ok=True): a file in the way raises."""
    folder = Path(folder)
    missing = []
    p = folder
    while not p.exists():
        missing.append(p)
        p = p.parent
    if not missing and not folder.is_dir():
        raise FileExistsError(errno.EEXIST, "not a folder", str(folder))
    for d in reversed(missing):  # a file in the way: mkdir raises NotADirectoryError
        try:
            d.mkdir()
        except FileExistsError:
            if not d.is_dir():
                raise
        fsync_dir(d.parent)
    return folder


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder, so that a rename into it (or a new name in it) survives a power cut.
    Nothing where folders cannot be opened (Windows) or a filesystem refuses to fsync one
    (EINVAL): the rename is then as durable as that platform makes it."""
    if os.name == "nt":
        return
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno != errno.EINVAL:
            raise
    finally:
        os.close(fd)


def cache_root() -> Path:
    """Where mcnd keeps what it can rebuild (compiled kernels, the descriptor model):
    $MCND_CACHE, default ~/.cache/mcnd. Nothing in it is needed for correctness."""
    return Path(os.environ.get("MCND_CACHE") or Path.home() / ".cache" / "mcnd")
