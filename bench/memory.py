"""Where one agent's memory goes: a `Pipeline` loop (tracker + mapper, no daemon) on one
agent's sequence, sampled every --every frames (issue #11, soak).

    .venv/bin/python bench/memory.py DATA [--frames 400] [--every 50] [--trace]
        [--set K=V ...] [--traj OUT.npy]

At each sample: RSS, then RSS after glibc's malloc_trim(0) (what is left is in use; the
difference is freed heap glibc kept), what malloc has handed out (mallinfo2), the live torch storages (MB, by dtype and shape),
the tracker's keyframes (mcnd.tracking.tracker._Keyframe.nbytes: the last window
keyframe, the mean of the older ones) and its edges; with --trace, tracemalloc's
largest growths since the last sample by file and line (numpy's buffers included; slow:
2-3x). --traj saves the trajectory (compare two commits to the bit with numpy). The
loop runs as the daemon's does, mapping.heap_trim_every included (--set
mapping.heap_trim_every=0 shows the untrimmed process). The soak's scene: bench/soak.py
makes WORK/scene_4x600_160x120 (the same as `python -m cli.main synth DIR --agents 4
--frames 600 --size 160x120 --noise kinect --seed 0`); DATA is its agent1.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
import tracemalloc
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def torch_storages() -> tuple[float, list]:
    """(MB of distinct live torch storages, the 6 largest (dtype, shape[1:]) groups)."""
    import torch

    seen, total, by = set(), 0, Counter()
    for o in gc.get_objects():
        try:
            if isinstance(o, torch.Tensor):
                s = o.untyped_storage()
                if s.data_ptr() in seen:
                    continue
                seen.add(s.data_ptr())
                total += s.nbytes()
                by[(str(o.dtype).replace("torch.", ""), tuple(o.shape[1:]))] += s.nbytes()
        except Exception:
            pass
    return total / 1e6, [(k, round(v / 1e6, 2)) for k, v in by.most_common(6)]


def malloc_mb() -> tuple[float, float]:
    """glibc's mallinfo2 over every arena: (MB handed out by malloc and not freed, mmapped
    chunks included; MB free inside the arenas, released pages included)."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]  # fmt: skip

    f = ctypes.CDLL(None).mallinfo2
    f.restype = MallInfo2
    m = f()
    return (m.uordblks + m.hblkhd) / 1e6, m.fordblks / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V")
    ap.add_argument("--traj", type=Path)
    a = ap.parse_args()

    import numpy as np

    from cli.options import LoaderOptions
    from mcnd.agent.pipeline import Pipeline, make_pose_source, rss_mb, setup_torch, trim_heap
    from mcnd.config import load_config

    cfg = load_config(overrides=["mapping.eval_views=1", *a.sets])
    setup_torch(1)
    seq = LoaderOptions("replica", 1, a.frames, None, None).open(a.data)
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, False))
    tr = pipe.pose_source
    if a.trace:
        tracemalloc.start(8)
    snap0, t0 = None, time.perf_counter()
    for i in range(len(seq)):
        pipe.step(seq.frame(i))
        if (i + 1) % a.every:
            continue
        gc.collect()
        before = rss_mb()
        t = time.perf_counter()
        trim_heap()
        t = time.perf_counter() - t
        after = rss_mb()  # before the scans below allocate
        used, free = malloc_mb()
        live, groups = torch_storages()
        kb = [kf.nbytes() for kf in tr.kfs]
        w = tr.window
        old = kb[:-w] if len(kb) > w else []
        edges = sum(e.nbytes() for e in tr.edges.values())
        print(
            f"frame {i + 1:4d} {time.perf_counter() - t0:6.0f} s: RSS {before:6.1f} MB, after"
            f" malloc_trim {after:6.1f} MB ({1e3 * t:.1f} ms); malloc in use {used:6.1f} MB;"
            f" torch {live:5.1f} MB;"
            f" keyframes {len(kb)}: window {kb[-1] / 1e3:.1f} kB, older"
            f" {sum(old) / max(1, len(old)) / 1e3:.1f} kB each, all {sum(kb) / 1e6:.2f} MB;"
            f" edges {len(tr.edges)}, {edges / 1e6:.2f} MB",
            flush=True,
        )
        print("    torch by dtype, shape[1:]:", groups, flush=True)
        if a.trace:
            snap = tracemalloc.take_snapshot()
            if snap0 is not None:
                for st in snap.compare_to(snap0, "lineno")[:8]:
                    print("   ", st, flush=True)
            snap0 = snap
    if a.traj:
        np.save(a.traj, tr.trajectory())


if __name__ == "__main__":
    main()
