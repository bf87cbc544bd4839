"""Size, write time and memory cost of a resume state (resume/state.pt) as a sequence goes on.

Runs the pipeline with the tracker (preset cpu, the settings given) on a synthetic
sequence, and every `--every` frames times Pipeline.snapshot() + save_state_atomic and
the state's size: what agent.resume_every_s costs. Each row also gives what the run
holds after the save, the heap trimmed (the daemon's loop trims it too): the anonymous
RSS and CPython's small-object arenas (where a save's small temporaries live; arenas
are rarely given back, so a save's high-water stays). `--saves` picks how the state is
written: fast (the saver's default, no pickle memo), memo (pickle's memo: every object
pickled kept alive to the end of the dump) or none (no saves: the run's own memory, the
reference for the other two). `--peak` also traces the save's Python heap peak
(tracemalloc; slower).

    PYTHONPATH=$PWD .venv/bin/python bench/resume_state.py --frames 120 --every 30
    PYTHONPATH=$PWD .venv/bin/python bench/resume_state.py --size 160x120 --frames 1500 \\
        --every 20 --report 100 --saves memo   # then --saves fast, --saves none
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from mcnd.agent import checkpoint as ck
    from mcnd.agent.memprobe import proc_status, pymalloc_stats
    from mcnd.agent.pipeline import Pipeline, make_pose_source, trim_heap
    from mcnd.config import load_config
    from mcnd.data import open_sequence

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--every", type=int, default=30, help="frames between two saves")
    ap.add_argument("--report", type=int, default=0, help="frames between rows (0: --every)")
    ap.add_argument("--size", default="320x240", help="WxH")
    ap.add_argument("--saves", choices=("fast", "memo", "none"), default="fast")
    ap.add_argument("--peak", action="store_true", help="trace each save's heap peak")
    ap.add_argument("--set", action="append", default=[], help="config override")
    a = ap.parse_args()
    width, height = (int(v) for v in a.size.lower().split("x"))
    report = a.report or a.every
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        # rendered in a child process: this one holds the pipeline alone (the renderer
        # leaves ~50 MB of CPython arenas behind)
        cmd = [sys.executable, "-m", "cli.main", "synth", str(Path(tmp) / "seq")]
        cmd += ["--agents", "1", "--frames", str(a.frames), "--size", a.size]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        seq = open_sequence(Path(tmp) / "seq" / "agent1")
        cfg = load_config("cpu", overrides=a.set)
        torch.manual_seed(0)
        pipe = Pipeline.from_config(
            cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, False)
        )
        print(f"{a.size}, preset cpu {a.set}, saves {a.saves} every {a.every} frames")
        print(
            "| frames | tracker keyframes | store keyframes | state MB | snapshot+write s"
            " | snapshot+save heap peak MB | anon RSS MB | CPython arenas MB |"
        )
        print("|---|---|---|---|---|---|---|---|")
        mb = dt = peak = None
        for i in range(len(seq)):
            pipe.step(seq.frame(i))
            last = i + 1 == len(seq)
            if a.saves != "none" and ((i + 1) % a.every == 0 or last):
                if a.peak:
                    import tracemalloc

                    tracemalloc.start()
                    base = tracemalloc.get_traced_memory()[0]
                t0 = time.perf_counter()
                state = {"format": 1, "p": pipe.snapshot()}
                path = Path(tmp) / "state.pt"
                if a.saves == "fast":
                    ck.save_state_atomic(path, state)
                else:  # the same file layout, written with pickle's memo
                    with open(path, "wb") as f:
                        ck._StateSaver(fast=False).write(state, f)
                del state
                dt = time.perf_counter() - t0
                if a.peak:
                    peak = (tracemalloc.get_traced_memory()[1] - base) / 1e6
                    tracemalloc.stop()
                mb = path.stat().st_size / 1e6
            if (i + 1) % report == 0 or last:
                trim_heap()
                anon = proc_status()["rss_anon_mb"]
                arenas = pymalloc_stats().get("arena_bytes", 0) / 1e6
                cells = [
                    i + 1,
                    len(pipe.pose_source.kfs),
                    len(pipe.store),
                    "-" if mb is None else f"{mb:.1f}",
                    "-" if dt is None else f"{dt:.2f}",
                    "-" if peak is None else f"{peak:.2f}",
                    f"{anon:.1f}",
                    f"{arenas:.1f}",
                ]
                print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


if __name__ == "__main__":
    main()
