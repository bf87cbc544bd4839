"""Where a daemon's memory goes, by attribute (issue #11, soak).

`held_bytes` walks an object graph and counts the numpy buffers, torch storages and
bytes it reaches (each once), and with py=True the Python objects themselves
(sys.getsizeof of each container, object and scalar: the links' send series, the
peers' dicts of poses are lists and dicts, not arrays). `attribute_table` gives that
per attribute of the pipeline, its tracker and the daemon, with the daemon's
collaboration state (loops, fusion, links, records, endgame, inbox) split one or two
levels further, what a daemon holds only with peers. `MemoryProbe` appends a table to
the run folder's memory.jsonl every `every` frames: a soak daemon started with the
environment variable MCND_MEMORY_EVERY=N (frames) does it (a diagnostic, off by
default; bench/soak.py --memory-every N sets it and prints the growth by attribute).
"""

from __future__ import annotations

import contextlib
import gc
import json
import sys
import threading
import time
import warnings
from array import array
from pathlib import Path

ENV = "MCND_MEMORY_EVERY"

# the daemon's attributes split further: what it holds with peers
SPLIT = ("loops", "fusion", "links", "records", "endgame", "inbox", "peers", "budgets",
         "encoders")  # fmt: skip


# the lock an object shares with the threads that change it (a LoopManager's `lock`, a
# Link's `_cond`, an Inbox's `_lock`): a walk reads the object under it (see held_bytes)
GUARDS = ("lock", "_lock", "_cond")
GUARD_TIMEOUT_S = 2.0  # a lock not had by then: that object is left out (skips), not waited on
_LOCK_TYPES = (type(threading.Lock()), type(threading.RLock()), threading.Condition)
_SYNC_TYPES = (*_LOCK_TYPES, threading.Event, threading.Semaphore)


def _guard_of(o: object):
    """o's own lock (a GUARDS attribute that is a Lock / RLock / Condition), else None."""
    d = getattr(o, "__dict__", None)
    if not isinstance(d, dict):
        return None
    for name in GUARDS:
        g = d.get(name)
        if isinstance(g, _LOCK_TYPES):
            return g
    return None


@contextlib.contextmanager
def holding(lock, held: set, skips: list | None, what: str = ""):
    """Yields True with `lock` taken (or None given, or already taken by this walk: ids in
    `held`), False when it could not be had within GUARD_TIMEOUT_S (what -> skips): a walk
    waits on no lock for long, so it cannot deadlock with a thread holding one it needs."""
    if lock is None or id(lock) in held:
        yield True
        return
    if not lock.acquire(timeout=GUARD_TIMEOUT_S):
        if skips is not None:
            skips.append(what or type(lock).__name__)
        yield False
        return
    held.add(id(lock))
    try:
        yield True
    finally:
        held.discard(id(lock))
        lock.release()


def held_bytes(
    root: object,
    max_depth: int = 12,
    seen: set | None = None,
    py: bool = False,
    skips: list | None = None,
    held: set | None = None,
) -> int:
    """Bytes of numpy arrays (their base buffers), torch storages and bytes objects
    reachable from root through dicts, lists, tuples, sets, deques and objects' __dict__ /
    __slots__ (modules, classes, functions and threads not followed); buffers in `seen`
    (keys shared across calls) are not counted again, and a buffer an array and a tensor
    share (torch.from_numpy) is counted once: both are keyed by its address. py: also sys.getsizeof of each
    container, object and scalar reached (once each). An object with its own lock (GUARDS:
    one another thread changes it under) is walked with that lock taken (held: the ids of
    those this walk holds); one whose lock is not had within GUARD_TIMEOUT_S is left out
    and its type named in `skips`."""
    seen = set() if seen is None else seen
    held = set() if held is None else held
    return _walk(root, 0, max_depth, seen, py, skips, held, None)


def _walk(root, d0: int, max_depth: int, seen: set, py: bool, skips, held: set, inside) -> int:
    """held_bytes from root at depth d0; `inside`: the guarded object whose lock is held."""
    import numpy as np
    import torch

    total, stack = 0, [(root, d0)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, np.ndarray | torch.Tensor):
            buf = _buffer(o)
            if buf is not None and buf[0] not in seen:
                seen.add(buf[0])
                total += buf[1]
            if isinstance(o, torch.Tensor) and o.grad is not None:
                stack.append((o.grad, d))
            continue
        if isinstance(o, bytes | bytearray | memoryview):
            if id(o) not in seen:
                seen.add(id(o))
                total += len(o)
            continue
        if isinstance(o, str | int | float | bool | type(None)):
            if py and id(o) not in seen:
                seen.add(id(o))
                total += sys.getsizeof(o)
            continue
        if d >= max_depth or id(o) in seen:
            continue
        if (
            isinstance(o, (type, type(sys), threading.Thread, *_SYNC_TYPES))
            or callable(o)
            and not hasattr(o, "__dict__")
        ):
            continue  # (locks and events hold no data; a Condition's own _lock is its lock)
        g = _guard_of(o) if o is not inside else None
        if g is not None:  # another thread's object: read under its lock
            with holding(g, held, skips, type(o).__name__) as ok:
                if ok:
                    total += _walk(o, d, max_depth, seen, py, skips, held, o)
                else:
                    seen.add(id(o))
            continue
        seen.add(id(o))
        if py:
            total += sys.getsizeof(o)
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in list(o.values()))
            stack.extend((k, d + 1) for k in list(o.keys()) if py or not isinstance(k, str | int))
        elif isinstance(o, list | tuple | set | frozenset) or type(o).__name__ == "deque":
            stack.extend((v, d + 1) for v in list(o))
        else:
            vs = getattr(o, "__dict__", None)
            if isinstance(vs, dict):
                stack.extend((v, d + 1) for v in list(vs.values()))
            for name in getattr(type(o), "__slots__", ()):
                if hasattr(o, name):
                    stack.append((getattr(o, name), d + 1))
    return total


def _tensor_bytes(x: object) -> int:
    """Bytes of a tensor's or array's own elements (0 for anything else)."""
    import numpy as np
    import torch

    if isinstance(x, torch.Tensor):
        return x.numel() * x.element_size()
    if isinstance(x, np.ndarray):
        return int(x.nbytes)
    return 0


def _buffer(x) -> tuple[tuple, int] | None:
    """(key, bytes) of the buffer an array (its base's) or a tensor (its storage's) holds,
    keyed by address: a tensor made by torch.from_numpy shares the array's buffer, and
    views share their base's, so each counts once; an empty one by its object. None for
    anything else, or a tensor without a storage."""
    import numpy as np
    import torch

    if isinstance(x, np.ndarray):
        while isinstance(x.base, np.ndarray):
            x = x.base
        return ("buf", x.__array_interface__["data"][0]) if x.nbytes else ("np", id(x)), x.nbytes
    if isinstance(x, torch.Tensor):
        try:
            s = x.untyped_storage()
        except Exception:
            return None
        return ("buf", s.data_ptr()) if s.nbytes() else ("t", id(s)), s.nbytes()
    return None


def unique_bytes(xs, seen: set | None = None) -> int:
    """Bytes of the tensors and arrays xs (anything else: none), each buffer once
    (`_buffer`), here and across calls given the same `seen` (the buffers' keys, updated)."""
    seen = set() if seen is None else seen
    n = 0
    for x in xs:
        buf = _buffer(x)
        if buf is not None and buf[0] not in seen:
            seen.add(buf[0])
            n += buf[1]
    return n


def _records_bytes(seq) -> int:
    """A list (or dict) of per-frame / per-keyframe records, estimated cheaply: its length
    times held_bytes (py=True) of its last item, plus the list itself."""
    if hasattr(seq, "nbytes") and callable(seq.nbytes):  # columnar (the tracker's frames)
        return seq.nbytes()
    if isinstance(seq, array):  # the stamps: the buffer is all
        return sys.getsizeof(seq)
    if not seq:
        return sys.getsizeof(seq) if seq is not None else 0
    last = seq[next(reversed(seq))] if isinstance(seq, dict) else seq[-1]
    return sys.getsizeof(seq) + len(seq) * held_bytes(last, py=True)


# (the pipeline's steps are a StepLog: running aggregates of a fixed size, not records)
RECORDS = (("pose_source", ("frames", "states", "_kf_frame")),
           ("", ("_stamps", "kf_log", "_kf_stamps")))  # fmt: skip


def _store_unwritten(daemon) -> int:
    """Bytes of the mapper's keyframe store reserved and not written (0 without one)."""
    st = getattr(getattr(daemon, "pipeline", None), "store", None)
    if st is None or not hasattr(st, "reserved_bytes"):
        return 0
    return st.reserved_bytes() - (st.nbytes() - 128 * len(st))


def data_bytes(pipeline) -> dict[str, int]:
    """The data a SLAM loop holds by design, by kind, in bytes, cheap enough to take at every
    heap trim (O(keyframes + edges), no walk of the whole daemon): `keyframes` the
    mapper's keyframe store (rows in use), `map` the fields' parameters, `optimiser`
    their Adam moments, `tracker` its keyframes' arrays, edges and the G / z tensors,
    `records` the per-frame and per-keyframe records (trajectory, stamps, logs: length x
    the last one's size). Only the pipeline's own objects, which the SLAM loop that calls
    this alone changes: a walk of the daemon's loops / fusion / snapshot raced the threads
    that change them (memory.jsonl's diagnostic table has those). RSS minus these is what
    the process holds that the data does not explain: code, libraries, the heaps' free
    pages, the Python objects' own headers, a step's temporaries, the peers' data."""
    out: dict[str, int] = {}
    out["keyframes"] = pipeline.store.nbytes()
    out["map"] = pipeline.map_bytes()
    mp = pipeline.mapper
    opts = [*mp._opts.values(), *([mp._beta_opt] if mp._beta_opt is not None else [])]
    out["optimiser"] = sum(
        _tensor_bytes(t) for o in opts for st in list(o.state.values()) for t in st.values()
    )
    tr = pipeline.pose_source
    n = 0
    for kf in list(getattr(tr, "kfs", ())):
        n += kf.nbytes()
    for e in list(getattr(tr, "edges", {}).values()):
        n += e.nbytes()  # in memory (spilled: on disk, not counted)
    n += _tensor_bytes(getattr(tr, "G", None)) + _tensor_bytes(getattr(tr, "z", None))
    out["tracker"] = n
    rec = 0
    for owner, names in RECORDS:
        o = getattr(pipeline, owner) if owner else pipeline
        for name in names:
            rec += _records_bytes(getattr(o, name, None))
    out["records"] = rec
    return out


def _objects(v: object) -> list[object] | None:
    """The values of a dict whose values are all plain objects (records, links), else None."""
    if isinstance(v, dict) and v and all(hasattr(x, "__dict__") for x in v.values()):
        return list(v.values())
    return None


def _split(v: object, prefix: str, seen: set, out: dict, py: bool, depth: int, w: tuple) -> None:
    """out[prefix.attr] per attribute of v (summed over the values of a dict of objects,
    as prefix[*].attr), `depth` levels down; the rest of v under prefix itself. v and each
    object of such a dict are read under their own lock (GUARDS) if they have one; w: the
    walk's (skips, held) (see held_bytes)."""
    skips, held = w
    with holding(_guard_of(v), held, skips, prefix) as ok:
        if not ok:
            out.setdefault(prefix, 0)
            return
        many = _objects(v)
        if depth > 0 and many is not None:
            for o in many:
                with holding(_guard_of(o), held, skips, f"{prefix}[*]") as ok_o:
                    if not ok_o:
                        continue
                    for name, x in sorted(vars(o).items()):
                        key = f"{prefix}[*].{name}"
                        out[key] = out.get(key, 0) + held_bytes(
                            x, seen=seen, py=py, skips=skips, held=held
                        )
            return
        if depth > 0 and hasattr(v, "__dict__") and not isinstance(v, type | type(sys)):
            for name, x in sorted(vars(v).items()):
                sub = _objects(x)
                if sub is not None and depth > 1:
                    _split(x, f"{prefix}.{name}", seen, out, py, depth - 1, w)
                else:
                    out[f"{prefix}.{name}"] = held_bytes(
                        x, seen=seen, py=py, skips=skips, held=held
                    )
            return
        out[prefix] = out.get(prefix, 0) + held_bytes(v, seen=seen, py=py, skips=skips, held=held)


def attribute_table(
    daemon, py: bool = False, split: tuple[str, ...] = (), skips: list | None = None
) -> dict[str, int]:
    """Bytes held under each attribute of the pipeline, its pose source, and the daemon
    (the pipeline's first: a buffer reached from both counts under the pipeline); the
    daemon's attributes named in `split` per their own attributes (two levels).

    Called from the SLAM thread between two frames (the pipeline is its own, idle); the
    daemon's attributes, which the net, loop and query threads change, are read under
    the daemon's `lock` and, for objects with their own (the loop manager's, a link's,
    the inbox's), under that one too; an attribute whose lock is not had within
    GUARD_TIMEOUT_S is left out (0 bytes) and named in `skips`. A walk holds at most the
    daemon's lock and the locks of the objects it is inside, and waits on none for long."""
    seen: set = set()
    held: set = set()
    out: dict[str, int] = {}
    w = (skips, held)
    p = daemon.pipeline
    for name, v in sorted(vars(p.pose_source).items()):
        out[f"tracker.{name}"] = held_bytes(v, seen=seen, py=py, skips=skips, held=held)
    for name, v in sorted(vars(p).items()):
        if name != "pose_source":
            out[f"pipeline.{name}"] = held_bytes(v, seen=seen, py=py, skips=skips, held=held)
    lock = getattr(daemon, "lock", None)
    lock = lock if isinstance(lock, _LOCK_TYPES) else None
    for name, v in sorted(vars(daemon).items()):
        if name == "pipeline":
            continue
        with holding(lock, held, skips, f"daemon.{name}") as ok:
            if not ok:
                out[f"daemon.{name}"] = 0
            elif name in split:
                _split(v, f"daemon.{name}", seen, out, py, 2, w)
            else:
                out[f"daemon.{name}"] = held_bytes(v, seen=seen, py=py, skips=skips, held=held)
    return out


def malloc_mb() -> tuple[float, float]:
    """glibc's mallinfo2 over every arena: (MB handed out and not freed, mmapped chunks
    included; MB free inside the arenas); (0, 0) without glibc."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]  # fmt: skip

    try:
        f = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return 0.0, 0.0
    f.restype = MallInfo2
    m = f()
    return (m.uordblks + m.hblkhd) / 1e6, m.fordblks / 1e6


@contextlib.contextmanager
def no_thread_switch(hold_s: float = 100.0):
    """While inside, the other threads of the process do not run (the switch interval at
    hold_s; the calls inside must not block). gc.get_objects() returns tuples another
    thread is still building (tuple(generator) resizes its tuple in place, which needs it
    referenced once): a list of them alive across a thread switch made that thread fail
    with "SystemError: Objects/tupleobject.c:927: bad argument to internal function" (a
    4-daemon soak: a daemon's SLAM and net threads, during this probe's walk)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(hold_s)
    try:
        time.sleep(0.02)  # the waits begun at the old interval run out
        yield
    finally:
        sys.setswitchinterval(old)


def py_objects() -> int:
    """Objects tracked by the garbage collector (none of another thread's tuples kept)."""
    with no_thread_switch():
        return len(gc.get_objects())


def py_types(min_count: int = 200) -> dict[str, int]:
    """The types of which the garbage collector tracks at least min_count objects:
    {qualified type name: count} (what the growth of py_objects is made of)."""
    from collections import Counter

    with no_thread_switch():
        objs = gc.get_objects()
        c = Counter(type(o) for o in objs)
        del objs  # before the other threads run again
    return {f"{t.__module__}.{t.__qualname__}": n for t, n in c.most_common() if n >= min_count}


def pymalloc_stats() -> dict[str, int]:
    """CPython's small-object allocator (objects of 512 bytes or less live in its 1 MiB
    arenas, outside glibc's malloc): {"arenas": arenas allocated now, "arena_bytes": their
    bytes, "used_bytes": bytes in allocated blocks, "free_bytes": in free blocks of used
    pools, "empty_pool_bytes": in unused pools} from sys._debugmallocstats (its report
    goes to fd 2, caught in a temporary file for the ~2 ms it takes: call it with the
    other threads held, no_thread_switch); {} where it is not CPython's."""
    import os
    import re
    import tempfile

    if not hasattr(sys, "_debugmallocstats"):
        return {}
    pats = {
        "arenas": r"# arenas allocated current\s*=\s*([\d,]+)",
        "arena_bytes": r"\d[\d,]* arenas \* \d+ bytes/arena\s*=\s*([\d,]+)",
        "used_bytes": r"# bytes in allocated blocks\s*=\s*([\d,]+)",
        "free_bytes": r"# bytes in available blocks\s*=\s*([\d,]+)",
        "empty_pool_bytes": r"\d+ unused pools \* \d+ bytes\s*=\s*([\d,]+)",
    }
    saved = os.dup(2)
    try:
        with tempfile.TemporaryFile() as f:
            os.dup2(f.fileno(), 2)
            try:
                sys._debugmallocstats()
            finally:
                os.dup2(saved, 2)
            f.seek(0)
            txt = f.read().decode(errors="replace")
    finally:
        os.close(saved)
    out = {}
    for k, pat in pats.items():
        m = re.search(pat, txt)
        if m:
            out[k] = int(m.group(1).replace(",", ""))
    return out


def torch_live_mb() -> float:
    """MB of the distinct torch storages alive in this process (through gc)."""
    import torch

    seen, total = set(), 0
    with warnings.catch_warnings(), no_thread_switch():  # warnings: torch's module aliases
        warnings.simplefilter("ignore")
        objs, o = gc.get_objects(), None
        for o in objs:
            try:
                if isinstance(o, torch.Tensor):
                    s = o.untyped_storage()
                    if s.data_ptr() not in seen:
                        seen.add(s.data_ptr())
                        total += s.nbytes()
            except Exception:
                pass
        del objs, o  # before the other threads run again
    return total / 1e6


def proc_status() -> dict:
    """RssAnon, RssFile (MB) and Threads of this process, from /proc/self/status."""
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                k = line.split(":")[0]
                if k in ("RssAnon", "RssFile"):
                    out[k.lower().replace("rss", "rss_") + "_mb"] = round(
                        int(line.split()[1]) / 1024, 1
                    )
                elif k == "Threads":
                    out["os_threads"] = int(line.split()[1])
    except OSError:
        pass
    return out


class MemoryProbe:
    """A line of memory.jsonl every `every` frames: RSS before and after gc + malloc_trim,
    RssAnon / RssFile, glibc's in-use and free heap, MKL's buffer pool (before the trim
    frees it), every live torch storage, counts of Python objects and threads, and
    attribute_table (py=True, SPLIT) as held: {attribute: bytes} (rows of 10 kB and more).
    The walk reads the daemon's objects under their locks (attribute_table): the other
    threads wait for it (walk_s), what it could not lock in time is listed (walk_skipped)."""

    def __init__(self, path: Path, every: int):
        self.path, self.every = Path(path), int(every)
        self.next = self.every
        self.path.unlink(missing_ok=True)

    @classmethod
    def from_env(cls, run_dir: Path, environ: dict) -> MemoryProbe | None:
        every = int(environ.get(ENV, "0") or 0)
        return cls(Path(run_dir) / "memory.jsonl", every) if every > 0 else None

    def due(self, frame: int) -> bool:
        return frame >= self.next

    def sample(self, daemon, frame: int, t_s: float, final: bool = False, stage: str = "") -> dict:
        """One line; final: a sample after the linger (the peers' fields held), stage
        "linger" (the linger just ended) or "end" (after the last fusion round and the
        global mesh: the peers' fields rebuilt for distillation too)."""
        from mcnd.agent.malloc import mkl_pool_bytes
        from mcnd.agent.pipeline import rss_mb, trim_heap

        t = time.perf_counter()
        rss, mkl = rss_mb(), mkl_pool_bytes()  # MKL's pool before the trim frees it
        gc.collect()
        trim_heap()
        trimmed, status, (used, free) = rss_mb(), proc_status(), malloc_mb()  # before the walk
        with no_thread_switch():
            pym = pymalloc_stats()
        skips: list[str] = []  # attributes whose lock the walk could not have (left out)
        table = attribute_table(daemon, py=True, split=SPLIT, skips=skips)
        doc = {
            "frame": int(frame),
            "final": bool(final),
            **({"stage": stage} if stage else {}),
            "t_s": round(float(t_s), 2),
            "rss_mb": round(rss, 1),
            "rss_trimmed_mb": round(trimmed, 1),  # after gc and malloc_trim(0)
            **status,
            "malloc_used_mb": round(used, 1),  # glibc: handed out and not freed
            "malloc_free_mb": round(free, 1),  # glibc: free inside the arenas
            # of malloc_used: the keyframe store's reserved rows not written (not resident)
            "store_unwritten_mb": round(_store_unwritten(daemon) / 1e6, 1),
            **{
                f"pymalloc_{k.replace('_bytes', '_mb')}": round(v / 1e6, 2) if k != "arenas" else v
                for k, v in pym.items()
            },  # CPython's small-object arenas (not in malloc)
            "mkl_pool_mb": round(mkl / 1e6, 2),  # MKL's work buffers (freed by the trim)
            "torch_live_mb": round(torch_live_mb(), 1),  # every live storage, reachable or not
            "py_objects": py_objects(),
            "py_types": py_types(),
            "threads": threading.active_count(),
            "keyframes": len(getattr(daemon, "my_kfs", ())),
            "held_mb": round(sum(table.values()) / 1e6, 2),
            "walk_s": round(time.perf_counter() - t, 2),
            "walk_skipped": skips,
            "held": {k: int(v) for k, v in sorted(table.items()) if v >= 10_000},
        }
        with open(self.path, "a") as f:
            f.write(json.dumps(doc) + "\n")
        while self.next <= frame:
            self.next += self.every
        return doc


def growth(samples: list[dict], from_frame: int = 100) -> list[tuple[str, float, int]]:
    """(attribute, MB per 100 frames, bytes at the last sample) from memory.jsonl samples at
    frames >= from_frame, the final one (after the linger) left out: the change between
    the first and the last such sample, largest growth first."""
    s = [x for x in samples if x["frame"] >= from_frame and not x.get("final")]
    if len(s) < 2 or s[-1]["frame"] <= s[0]["frame"]:
        return []
    a, b = s[0]["held"], s[-1]["held"]
    span = (s[-1]["frame"] - s[0]["frame"]) / 100
    rows = [(k, (b.get(k, 0) - a.get(k, 0)) / 1e6 / span, b.get(k, 0)) for k in {*a, *b}]
    return sorted(rows, key=lambda r: -r[1])
