"""An append-only spill file for the tracker's keyframe history (issue #11, soak).

Keyframes out of the window keep their compact images (PNG bytes) and their flow-size
depth for loops, the global BA and relocalisation only: `SpillFile.put` writes such a
buffer to an unlinked temporary file and gives back a `Spilled` handle that reads it
back, byte for byte, on use (`data`, `array`). The file has no name on disk (it goes
with the process, a kill -9 included) and is read through the page cache, so a long
run's keyframe history is no longer in the process's RSS.

A `Spilled` pickles as what it holds (`Png` bytes or the array), so a resume state
written with torch.save needs no spill file to load. checkpoint.save_state_atomic does not
read it back: it copies the bytes file to file (`SpillFile.copy_into`) into the state.
"""

from __future__ import annotations

import os
import tempfile
import threading

import numpy as np


class SpillFile:
    """Buffers appended to one unlinked temporary file in `folder` ("" or None: the
    system's temporary folder), read back by offset; safe to read from any thread."""

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = str(folder) if folder else None
        self._f = None
        self._end = 0
        self._lock = threading.Lock()
        self._layouts: dict[tuple, tuple] = {}  # (dtype, shape) -> the one tuple all share

    def layout(self, dtype: str, shape: tuple) -> tuple[str, tuple]:
        """(dtype, shape) as one object shared by every buffer of that layout: a long run
        spills ~8 arrays a keyframe, of a few layouts, and each handle held its own dtype
        string and shape tuple (small Python objects for the whole run)."""
        key = (dtype, tuple(shape))
        return self._layouts.setdefault(key, key)

    def put(self, data: bytes | memoryview) -> tuple[int, int]:
        """Append data; its (offset, length)."""
        with self._lock:
            if self._f is None:
                self._f = tempfile.TemporaryFile(prefix="mcnd-spill-", dir=self.folder)
            off, n = self._end, len(data)
            done = 0
            while done < n:
                done += os.pwrite(self._f.fileno(), memoryview(data)[done:], off + done)
            self._end += n
            return off, n

    def get(self, off: int, n: int) -> bytes:
        fd = self._f.fileno()
        out = os.pread(fd, n, off)
        while len(out) < n:  # a short read (signals, huge buffers)
            out += os.pread(fd, n - len(out), off + len(out))
        return out

    def copy_into(self, off: int, n: int, fd: int, dst: int) -> None:
        """Copy bytes [off, off + n) of the file to offset dst of the open file fd, in the
        kernel where it can (copy_file_range), else through a 1 MB buffer: the bytes never
        land in this process's heap whole (a resume state's spilled keyframes)."""
        if self._f is None:
            raise ValueError("spill file is closed")
        src, end = self._f.fileno(), off + n
        while off < end:
            try:
                k = os.copy_file_range(src, fd, end - off, off, dst)
            except OSError:  # another filesystem, no such call: buffered
                k = os.pwrite(fd, os.pread(src, min(end - off, 1 << 20), off), dst)
            if k <= 0:
                raise OSError(f"spill file: short copy at offset {off} of {end}")
            off, dst = off + k, dst + k

    @property
    def nbytes(self) -> int:
        """Bytes written to the file so far."""
        return self._end

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                self._f.close()
                self._f = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


class Spilled:
    """A buffer in a SpillFile: PNG bytes (no dtype: array() decodes them) or a raw array
    (its dtype and shape: array() rebuilds it bit for bit; value() gives it back as the
    CPU tensor it was when made from one)."""

    __slots__ = ("store", "off", "n", "dtype", "shape", "tensor")

    def __init__(self, store: SpillFile, off: int, n: int, dtype=None, shape=None, tensor=False):
        self.store, self.off, self.n = store, off, n
        self.dtype, self.shape, self.tensor = dtype, shape, tensor

    @classmethod
    def png(cls, store: SpillFile, data: bytes) -> Spilled:
        return cls(store, *store.put(data))

    @classmethod
    def raw(cls, store: SpillFile, a) -> Spilled:
        """a: an array or a tensor (moved to the CPU)."""
        tensor = not isinstance(a, np.ndarray)
        a = np.ascontiguousarray(a.detach().cpu().numpy() if tensor else a)
        return cls(store, *store.put(a.data.cast("B")), *store.layout(a.dtype.str, a.shape), tensor)

    @property
    def data(self) -> bytes:
        return self.store.get(self.off, self.n)

    def array(self) -> np.ndarray:
        if self.dtype is None:
            from mcnd.tracking.tracker import _Png

            return _Png(self.data).array()
        return np.frombuffer(bytearray(self.data), np.dtype(self.dtype)).reshape(self.shape)

    def value(self):
        """The array, or the tensor when it was made from one."""
        if self.tensor:
            import torch

            return torch.from_numpy(self.array())
        return self.array()

    def __reduce__(self):
        if self.dtype is None:
            from mcnd.tracking.tracker import _Png

            return (_Png, (self.data,))
        if self.tensor:
            import torch

            return (torch.from_numpy, (self.array(),))
        return self.array().__reduce__()
