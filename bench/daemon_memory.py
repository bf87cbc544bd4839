"""Where a lone daemon's memory goes beyond `Pipeline.step` (issue #11, soak): one agent
daemon (`run_agent`, no peers, its own zenoh session on loopback) in this process,
sampled by a thread every --every frames.

    .venv/bin/python bench/daemon_memory.py DATA [--frames 600] [--every 100]
        [--trace-from 100] [--set K=V ...] [--out DIR]

At each sample (what bench/memory.py gives for the Pipeline alone, here inside the
daemon): RSS, RSS after glibc's malloc_trim(0) (in use), the live torch storages, and
the numpy / torch / bytes held under each attribute of the daemon and of its pipeline
(`held_bytes`: a walk of the object graph, each buffer counted once, under the first
attribute that reaches it), with the change since the last sample; with --trace-from F,
tracemalloc starts at frame F and each later sample prints the largest growths since
the previous one by file and line (numpy's buffers included; torch's are not: they are
in the attribute table). The sampler reads the daemon's progress while SLAM runs (no
lock taken for the walk: a sample is a little blurred, not wrong). DATA: an agent of
bench/soak.py's scene (WORK/scene_4x600_160x120/agent1); the soak's flags are the
defaults here (mapping.eval_views=1, agent.resume_every_s=30, linger 0).
"""

from __future__ import annotations

import argparse
import gc
import socket
import sys
import threading
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.memory import malloc_mb, torch_storages  # noqa: E402
from mcnd.agent.memprobe import attribute_table, held_bytes  # noqa: E402, F401


def rss_parts() -> str:
    """RssAnon / RssFile of this process (MB), from /proc/self/status."""
    got = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("RssAnon:", "RssFile:")):
                got[line.split(":")[0]] = int(line.split()[1]) / 1024
    return f"anon {got.get('RssAnon', 0):.1f}, file {got.get('RssFile', 0):.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument(
        "--trace-from", type=int, default=0, help="tracemalloc from this frame (0: off)"
    )
    ap.add_argument("--top", type=int, default=12, help="rows of each growth table")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V")
    ap.add_argument("--rss-every", type=float, default=1.0, help="RSS sample period (s)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/mcnd_daemon_memory"))
    a = ap.parse_args()

    import shutil

    from cli.options import LoaderOptions
    from mcnd.agent import daemon as dm
    from mcnd.agent.pipeline import rss_mb, trim_heap
    from mcnd.config import load_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sets = ["mapping.eval_views=1", "agent.resume_every_s=30", "agent.linger_s=0", *a.sets]
    cfg = load_config(overrides=sets)
    cfg.net.listen = [f"tcp/127.0.0.1:{port}"]
    seq = LoaderOptions("replica", 1, a.frames, None, None).open(a.data)
    shutil.rmtree(a.out, ignore_errors=True)

    got: dict = {}
    run = dm.Daemon.run

    def run_and_expose(self):  # the daemon run_agent builds, for the sampler
        got["daemon"] = self
        return run(self)

    dm.Daemon.run = run_and_expose
    t0 = time.perf_counter()

    def sample(d, mark: int, prev: dict) -> dict:
        gc.collect()
        before = rss_mb()
        trim_heap()
        after = rss_mb()
        parts = rss_parts()
        used, free = malloc_mb()
        live, groups = torch_storages()
        table = attribute_table(d)
        kb = [kf.nbytes() for kf in d.pipeline.pose_source.kfs]
        print(
            f"frame {mark:4d} {time.perf_counter() - t0:6.0f} s: RSS {before:6.1f} MB, after"
            f" malloc_trim {after:6.1f} MB ({parts}); malloc in use {used:6.1f} MB, free in"
            f" arenas {free:5.1f} MB; torch {live:5.1f} MB; keyframes {len(kb)}"
            f" ({sum(kb) / 1e6:.2f} MB as _Keyframe.nbytes); steps {len(d.pipeline.steps)}",
            flush=True,
        )
        print("    torch by dtype, shape[1:]:", groups, flush=True)
        rows = sorted(table.items(), key=lambda kv: -max(kv[1], abs(kv[1] - prev.get(kv[0], 0))))
        print("    held MB (change since the last sample):", flush=True)
        for k, v in rows[: a.top]:
            print(f"      {k:36s} {v / 1e6:8.2f} ({(v - prev.get(k, 0)) / 1e6:+7.2f})", flush=True)
        print(f"      {'all':36s} {sum(table.values()) / 1e6:8.2f}"
              f" ({(sum(table.values()) - sum(prev.values())) / 1e6:+7.2f})", flush=True)  # fmt: skip
        return table

    def sampler() -> None:
        while "daemon" not in got:
            time.sleep(0.05)
        d = got["daemon"]
        prev: dict = {}
        snap0 = None
        marks = list(range(a.every, a.frames + 1, a.every))
        trace_marks = sorted({a.trace_from, *marks}) if a.trace_from > 0 else marks
        for mark in trace_marks:
            while d.progress.frame < mark and not d.finished.is_set():
                time.sleep(0.02)
            if d.finished.is_set():
                return
            if a.trace_from > 0 and mark == a.trace_from:
                tracemalloc.start(10)
                snap0 = tracemalloc.take_snapshot()
                print(f"frame {mark:4d}: tracemalloc started", flush=True)
                if mark not in marks:
                    continue
            prev = sample(d, mark, prev)
            if snap0 is not None and mark > a.trace_from:
                snap = tracemalloc.take_snapshot().filter_traces(
                    [tracemalloc.Filter(False, tracemalloc.__file__)]
                )
                print("    tracemalloc growth since the last sample, by line:", flush=True)
                for st in snap.compare_to(snap0, "lineno")[: a.top]:
                    print("      ", st, flush=True)
                top = snap.compare_to(snap0, "traceback")[:3]
                for st in top:
                    print(f"      traceback of {st.size_diff / 1e6:+.2f} MB:", flush=True)
                    for line in st.traceback.format()[-10:]:
                        print("        ", line, flush=True)
                snap0 = snap

    rss_log: list[tuple[int, float]] = []  # (frame, RSS MB) every --rss-every s, as the soak

    def rss_sampler() -> None:
        while "daemon" not in got:
            time.sleep(0.05)
        d = got["daemon"]
        while not d.finished.is_set() and d.progress.frame < a.frames:
            rss_log.append((d.progress.frame, rss_mb()))
            time.sleep(a.rss_every)

    th = threading.Thread(target=sampler, name="sampler", daemon=True)
    th.start()
    th2 = threading.Thread(target=rss_sampler, name="rss", daemon=True)
    th2.start()
    rc = dm.run_agent(cfg, seq, a.out)
    th.join(timeout=600)
    print(
        f"RSS every {a.rss_every:g} s while SLAM runs, by 100 frames: median / max MB", flush=True
    )
    meds = []
    for lo in range(0, a.frames, 100):
        b = sorted(r for f, r in rss_log if lo <= f < lo + 100)
        if b:
            meds.append((lo + 50, b[len(b) // 2]))
            print(f"    {lo:4d}-{lo + 99:4d}: {b[len(b) // 2]:6.1f} / {b[-1]:6.1f} ({len(b)})")
    after = [(f, m) for f, m in meds if f >= 100]
    if len(after) > 1:
        import numpy as np

        slope = np.polyfit([f for f, _ in after], [m for _, m in after], 1)[0] * 100
        print(f"    slope of the medians after frame 100: {slope:.1f} MB / 100 frames")
    d = got.get("daemon")
    st = d.status_doc() if d is not None else {}
    print(f"exit {rc}; frames {st.get('frame')}, keyframes {st.get('keyframes')},"
          f" cpu {st.get('cpu_s')} s, slam {st.get('slam_s')} s", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
