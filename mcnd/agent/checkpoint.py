"""Run-folder persistence: atomic writes of field weights, keyframes, poses and versions
(TUM trajectory files: mcnd.eval.trajectory.write_tum).

Every file is written to a temporary sibling, fsynced and moved into place with
os.replace, then the folder is fsynced (mcnd.fileio.write_atomic_with): a crash leaves
either the old or the new file, never half, and after a power cut the new one stays.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import pickle
import struct
import sys
import time
import types
import warnings
import weakref
from pathlib import Path

import numpy as np

from mcnd.fileio import write_atomic, write_atomic_with
from mcnd.tracking.spill import Spilled


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    write_atomic(path, npz_bytes(arrays))


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def save_json_atomic(path: str | Path, obj) -> None:
    write_atomic(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def save_checkpoint(
    ckpt_dir: str | Path,
    field_state: dict[str, np.ndarray],
    keyframes: dict[str, np.ndarray],
    versions: dict,
) -> None:
    """checkpoint/: field.npz (named float32 arrays), keyframes.npz (ids, submaps, poses,
    pixels), versions.json. Each file is atomic; versions.json is written last."""
    d = Path(ckpt_dir)
    save_npz_atomic(d / "field.npz", field_state)
    save_npz_atomic(d / "keyframes.npz", keyframes)
    save_json_atomic(d / "versions.json", versions)


def load_checkpoint(ckpt_dir: str | Path):
    """-> (field_state, keyframes, versions) as saved by save_checkpoint."""
    d = Path(ckpt_dir)
    versions = json.loads((d / "versions.json").read_text())
    return load_npz(d / "field.npz"), load_npz(d / "keyframes.npz"), versions


# resume/state.pt (save_state_atomic): one file, written to a tmp sibling and moved into
# place. Layout: MAGIC, then three little-endian u64 (the torch.save zip's length, the
# blob's offset and length), zero padding to _HEAD bytes, the zip, zero padding, the blob.
# The zip holds the state; in it, numpy arrays and PNG bytes over INLINE_MAX_BYTES are
# storage records of their own (zero-copy tensors, not inline in data.pkl, which torch
# builds in memory twice), and spilled buffers (mcnd.tracking.spill) are references into
# the blob, into which they are copied from the spill file in the kernel. A state written
# by plain torch.save (before this layout) still loads. The pickle has no memo (see
# _StateSaver): an array, tensor, spilled buffer or PNG is _keep(index, how to make it)
# the first time and _kept(index) after, resolved by load_state's unpickler.
MAGIC = b"MCNDST\x00\x02"
_HEAD = 64
_BLOB_ALIGN = 4096
INLINE_MAX_BYTES = 4096  # arrays and bytes up to this size stay inline in data.pkl


def _array_from_tensor(t, dtype, shape, fortran: bool) -> np.ndarray:
    """The array a state's tensor record holds (save side: _StateSaver.reduce)."""
    a = t.numpy()
    if a.dtype != dtype:  # stored as its bytes
        a = a.view(dtype)
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def _png_from_tensor(t):
    from mcnd.tracking.tracker import _Png

    return _Png(t.numpy().tobytes())


def _from_blob(pos: int, n: int, dtype, shape, tensor: bool):
    """What a state's spilled buffer pickles as; load_state's unpickler resolves it to
    _read_blob on the file being loaded (_unpickle_module), nothing else can."""
    raise ValueError("a resume state's spilled buffer read outside load_state")


def _keep(idx: int, func, args, state=None):
    """What the first reference to an array, tensor or buffer of a fast-mode state
    pickles as (the object is func(*args), then state set); _kept(idx) the next ones.
    load_state's unpickler resolves both to a table of that load (_unpickle_module)."""
    raise ValueError("a resume state's shared object read outside load_state")


def _kept(idx: int):
    """See _keep."""
    raise ValueError("a resume state's shared object read outside load_state")


def _keep_into(table: dict, idx: int, func, args, state=None):
    """_keep as load_state resolves it: the object made and put in the load's table."""
    obj = func(*args)
    if state is not None:
        obj.__setstate__(state)
    table[idx] = obj
    return obj


def _kept_from(table: dict, idx: int):
    """_kept as load_state resolves it: the object _keep put in the table at idx."""
    try:
        return table[idx]
    except KeyError:
        raise ValueError(f"shared object {idx} referred to before it is defined") from None


def _read_blob(src: tuple[int, int, int], pos: int, n: int, dtype, shape, tensor: bool):
    """A spilled buffer of the state in the file src = (fd, blob offset, blob length), as
    Spilled.__reduce__ gives it: _Png for PNG bytes (dtype None), else the array, or the
    tensor when it was made from one."""
    fd, base, size = src
    if pos < 0 or pos + n > size:
        raise ValueError(f"spilled buffer [{pos}, {pos + n}) outside the blob of {size} bytes")
    if dtype is None:
        from mcnd.tracking.tracker import _Png

        buf = bytearray(n)
        if _pread_into(fd, memoryview(buf), base + pos) < n:
            raise ValueError("resume state truncated in its blob")
        return _Png(bytes(buf))
    a = np.empty(shape, np.dtype(dtype))
    if a.nbytes != n:
        raise ValueError(f"spilled buffer of {n} bytes is not a {dtype} {shape} array")
    if _pread_into(fd, memoryview(a.reshape(-1).view(np.uint8)), base + pos) < n:
        raise ValueError("resume state truncated in its blob")
    if tensor:
        import torch

        return torch.from_numpy(a)
    return a


def _pread_into(fd: int, view: memoryview, off: int) -> int:
    """Fill the byte view from offset off of fd (short reads retried); the bytes read,
    fewer than len(view) only at the end of the file."""
    done = 0
    while done < len(view):
        k = os.preadv(fd, [view[done:]], off + done)
        if k <= 0:
            break
        done += k
    return done


class _StatePickler(pickle.Pickler):
    """torch.save's pickler: the rules of the saver a subclass made for one save refers
    to (_StateSaver.write; weakly: a class is in a reference cycle of its own, freed by
    the cyclic GC only), no memo when saver.fast."""

    saver_ref: weakref.ref

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.saver = self.saver_ref()
        self.fast = self.saver.fast

    def reducer_override(self, obj):
        return self.saver.reduce(obj)


class _StateSaver:
    """One save's pickling rules (torch.save's pickle_module): see MAGIC above. `extents`
    are the spilled buffers to copy into the blob: (store, offset, length, blob offset).

    `fast`: the pickler keeps no memo (pickle's fast mode). A memo holds every object
    pickled, with the tuples, dicts and ints each reduce made for it, until the dump
    ends: O(keyframes) small objects alive at once, a high-water of the CPython arenas
    that stays after the save (a tracker's state at 138 keyframes: heap peak 2.80 MB
    over the state with the memo, 1.69 without; 1500 frames at 160x120 saving every 20:
    arenas at the end 69.2 MB with the memo, 67.1 without, as with no saves). Without
    it what a state holds twice would be written twice and load as two objects, so the
    saver keeps identity itself for the objects that are data (numpy arrays, tensors,
    spilled buffers, PNG bytes: _keep / _kept, one table entry each) and the rest of a
    resume state is a tree (no dict, list or record in it referenced twice: test_resume
    checks the parts of a daemon's); a cycle is a ValueError (save_state_atomic then
    saves with the memo). Strings, classes and dtypes are written again where the memo
    would refer back (0.7 % more bytes on that state)."""

    def __init__(self, arrays: bool = True, fast: bool = True):
        self.arrays = arrays  # False: numpy arrays pickled inline, as torch.save does
        self.extents: list[tuple[object, int, int, int]] = []
        self.blob_len = 0
        self._png = getattr(sys.modules.get("mcnd.tracking.tracker"), "_Png", None)
        self.fast = fast
        self._kept: dict[int, int] = {}  # id of an object written -> its index in _alive
        self._alive: list[object] = []  # those objects, alive till the end (ids unique)
        import torch

        self._tensor = torch.Tensor

    def reduce(self, obj):
        t = type(obj)
        if not self.fast or not (
            t is np.ndarray or t is Spilled or t is self._png or isinstance(obj, self._tensor)
        ):
            return self._reduce(obj, t)
        idx = self._kept.get(id(obj))
        if idx is not None:  # written before: a reference to it
            return _kept, (idx,)
        r = self._reduce(obj, t)
        if r is NotImplemented:
            r = obj.__reduce_ex__(2)  # torch.save's protocol
            if not isinstance(r, tuple) or len(r) > 3:
                return r  # not a form _keep rebuilds: no identity kept
        idx = self._kept[id(obj)] = len(self._alive)
        self._alive.append(obj)
        return _keep, (idx, *r)

    def _reduce(self, obj, t):
        if t is np.ndarray and self.arrays:
            return self._array(obj)
        if t is Spilled:
            pos = self.blob_len
            self.extents.append((obj.store, obj.off, obj.n, pos))
            self.blob_len += obj.n
            return _from_blob, (pos, obj.n, obj.dtype, obj.shape, obj.tensor)
        if t is self._png and len(obj.data) > INLINE_MAX_BYTES:
            import torch

            with warnings.catch_warnings():  # read-only bytes: torch.save only reads them
                warnings.filterwarnings("ignore", "The given buffer is not writable")
                return _png_from_tensor, (torch.frombuffer(obj.data, dtype=torch.uint8),)
        return NotImplemented

    @staticmethod
    def _array(a: np.ndarray):
        if a.dtype.hasobject or a.nbytes <= INLINE_MAX_BYTES:
            return NotImplemented
        import torch

        fortran = not a.flags.c_contiguous and a.flags.f_contiguous
        c = a.T if fortran else np.ascontiguousarray(a)  # a copy only when neither
        flat = c.reshape(-1)
        if flat.dtype.byteorder == ">" or flat.dtype.kind not in "biufc":
            flat = flat.view(np.uint8)  # torch has no such dtype: its bytes
        with warnings.catch_warnings():  # read-only arrays: torch.save only reads them
            warnings.filterwarnings("ignore", "The given NumPy array is not writable")
            try:
                t = torch.from_numpy(flat)
            except TypeError:  # a dtype this torch lacks (uint16 on old ones)
                t = torch.from_numpy(flat.view(np.uint8))
        return _array_from_tensor, (t, a.dtype, a.shape, fortran)

    def write(self, state: dict, f) -> None:
        """The state to the open file f (at offset 0), in the layout above."""
        import torch

        f.write(bytes(_HEAD))
        # the saver in no reference cycle: what it holds goes when the save returns (a
        # saver its pickler class referred to waited for the cyclic GC, which kept
        # several: +12 MB of RSS at frame 300 of a run saving every 20 frames)
        module = types.ModuleType("mcnd_state_pickle")
        module.Pickler = type("Pickler", (_StatePickler,), {"saver_ref": weakref.ref(self)})
        torch.save(state, f, pickle_module=module)
        f.flush()
        zip_len = f.tell() - _HEAD
        blob_off = -(-f.tell() // _BLOB_ALIGN) * _BLOB_ALIGN
        fd = f.fileno()
        run = None  # adjacent extents of one store, copied at once
        for store, off, n, pos in [*self.extents, (None, 0, 0, 0)]:
            if run and run[0] is store and run[1] + run[2] == off and run[3] + run[2] == pos:
                run[2] += n
                continue
            if run and run[2]:
                run[0].copy_into(run[1], run[2], fd, blob_off + run[3])
            run = [store, off, n, pos]
        head = MAGIC + struct.pack("<QQQ", zip_len, blob_off, self.blob_len)
        os.pwrite(fd, head.ljust(_HEAD, b"\0"), 0)


def save_state_atomic(path: str | Path, state: dict) -> None:
    """A resume state (nested dicts/dataclasses of tensors, arrays and spilled buffers)
    written atomically: a crash leaves the previous state or this one, never half; the
    file holds everything (spilled buffers too: it needs no spill file to load).
    Streamed into the file: numpy arrays and PNG bytes go out as zero-copy storage records
    and spilled buffers are copied file to file in the kernel (layout: MAGIC above), so the
    save holds no copy of them (before: pickled inline, so data.pkl, a BytesIO of ~all of
    them, and its getvalue copy, with the spilled buffers read back: 1334 MB peak over a
    351 MB process on the 7x6x3 m room at frame 382)."""

    def write(f) -> None:
        arrays = fast = True
        while True:
            try:
                return _StateSaver(arrays, fast).write(state, f)
            except RuntimeError as e:  # an array and a tensor of another dtype share memory
                if not arrays or "view the same data as different types" not in str(e):
                    raise
                arrays = False
            except ValueError as e:  # a cycle: fast mode cannot write it
                if not fast or "fast mode" not in str(e):
                    raise
                fast = False
            f.seek(0)
            f.truncate()

    write_atomic_with(path, write)


def _unpickle_module(src: tuple[int, int, int]) -> types.ModuleType:
    """A pickle module for torch.load whose unpickler reads the spilled buffers of the
    state from the blob src = (fd, offset, length) of its file."""

    table: dict[int, object] = {}  # _keep's objects, by index
    own = {
        "_from_blob": functools.partial(_read_blob, src),
        "_keep": functools.partial(_keep_into, table),
        "_kept": functools.partial(_kept_from, table),
    }

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if module == __name__ and name in own:
                return own[name]
            return super().find_class(module, name)

    m = types.ModuleType("mcnd_state_unpickle")
    m.Unpickler, m.load = Unpickler, pickle.load
    return m


class _Window(io.RawIOBase):
    """Bytes [start, start + size) of the file fd as a seekable read-only file."""

    def __init__(self, fd: int, start: int, size: int):
        self._fd, self._start, self._size, self._pos = fd, start, size, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = 0) -> int:
        self._pos = max(0, pos + (0, self._pos, self._size)[whence])
        return self._pos

    def readinto(self, b) -> int:
        view = memoryview(b).cast("B")
        n = min(len(view), max(0, self._size - self._pos))
        done = _pread_into(self._fd, view[:n], self._start + self._pos)
        self._pos += done
        return done


def load_state(path: str | Path) -> dict:
    """A state written by save_state_atomic (or, before its layout, by torch.save);
    InputError naming the file when it is missing or cannot be read (truncated, not a
    state, from another layout)."""
    import torch

    from mcnd.errors import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no resume state (nothing was checkpointed; run without --resume)")
    try:
        with open(p, "rb") as f:
            head = f.read(_HEAD)
            if head[: len(MAGIC)] != MAGIC:  # a plain torch.save (or not a state)
                state = torch.load(p, map_location="cpu", weights_only=False)
            else:
                if len(head) < _HEAD:
                    raise ValueError("truncated header")
                zip_len, blob_off, blob_len = struct.unpack_from("<QQQ", head, len(MAGIC))
                size = os.fstat(f.fileno()).st_size
                if _HEAD + zip_len > size or (blob_len and blob_off + blob_len > size):
                    raise ValueError(f"truncated: {size} bytes, the header says more")
                window = _Window(f.fileno(), _HEAD, zip_len)
                module = _unpickle_module((f.fileno(), blob_off, blob_len))
                state = torch.load(
                    window, map_location="cpu", weights_only=False, pickle_module=module
                )
    except Exception as e:  # torch raises many kinds on a truncated or foreign file
        raise InputError(p, f"unreadable resume state ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or "format" not in state:
        raise InputError(p, "not an mcnd resume state")
    return state


RESUME_FORMAT = 1  # layout of resume/state.pt: format, agent, n_frames, next_frame, parts


def load_resume(path: str | Path, agent: int, n_frames: int) -> dict:
    """The resume state at path for this agent (0: `mcnd run`) and a sequence of
    n_frames; InputError naming the file when it is missing, unreadable or another's."""
    from mcnd.errors import InputError

    state = load_state(path)
    got = (state.get("format"), state.get("agent"), state.get("n_frames"))
    if got != (RESUME_FORMAT, agent, n_frames):
        raise InputError(
            path,
            f"is a state of format {got[0]}, agent {got[1]}, {got[2]} frames; this run is"
            f" format {RESUME_FORMAT}, agent {agent}, {n_frames} frames",
        )
    return state


@contextlib.contextmanager
def restoring(path: str | Path):
    """Around restore calls: a state that does not fit the components built from this
    configuration (other shapes, fields, settings) is an InputError naming the file."""
    from mcnd.errors import InputError

    try:
        yield
    except InputError as e:
        raise InputError(path, f"does not fit this configuration ({e})") from None
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as e:
        raise InputError(
            path, f"does not fit this configuration ({type(e).__name__}: {e})"
        ) from None


class ResumeWriter:
    """Writes resume states (save_state_atomic) to `path` at most every `every_s`
    seconds (0: never), each between two steps: `next_frame` is the first frame not
    done. The state grows with the run (the tracker's keyframes: ~0.7 MB each at
    320x240), so after a save that took t seconds the next waits at least
    t / `max_share` (0: no such bound): saving costs at most that share of the run.
    A crash loses the frames since the last state written, i.e. at most
    `interval_s()` of SLAM."""

    def __init__(
        self, path: str | Path, every_s: float, agent: int, n_frames: int, max_share: float = 0.0
    ):
        self.path, self.every_s = Path(path), float(every_s)
        self.max_share = float(max_share)
        self.agent, self.n_frames = agent, n_frames
        self._last_t = time.monotonic()
        self.last_cost_s = 0.0  # how long the last save took
        self.saved_at = -1  # next_frame of the last state written

    def interval_s(self) -> float:
        """The wait after the last save before the next is due (s)."""
        if self.max_share <= 0:
            return self.every_s
        return max(self.every_s, self.last_cost_s / self.max_share)

    def due(self, next_frame: int, force: bool = False) -> bool:
        if self.every_s <= 0 or next_frame == self.saved_at:
            return False
        return force or time.monotonic() - self._last_t >= self.interval_s()

    def save(self, next_frame: int, **parts) -> float:
        """Write the state now; the seconds it took."""
        t0 = time.monotonic()
        state = {
            "format": RESUME_FORMAT,
            "agent": self.agent,
            "n_frames": self.n_frames,
            "next_frame": int(next_frame),
            **parts,
        }
        save_state_atomic(self.path, state)
        self._last_t, self.saved_at = time.monotonic(), int(next_frame)
        self.last_cost_s = self._last_t - t0
        return self.last_cost_s
