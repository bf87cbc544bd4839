"""Peak RSS of the heavy one-off phases of a run, from its resume state (issue #11: where a
`mcnd run`'s peak comes from).

    .venv/bin/python bench/peak_phases.py RUN DATA [--phases global_ba,save,mesh,views]

RUN is a finished `mcnd run` folder that has resume/state.pt and config.toml, and DATA is its
sequence. The pipeline is restored from the state (one torch thread). Each phase then runs
once while a thread samples the RSS every 10 ms and keeps the main thread's stack at the
highest RSS it saw. Printed per phase: RSS before, the peak, CPU s, and that stack's last
frames, with the phase's CPU and wall s. The phases:

- global_ba: Tracker._global_solve (pose graph + global BA over every keyframe: what a loop
  closure runs). If the state has no loop edge yet, the first odometry edge becomes one, at
  its current relative pose.
- save: Pipeline.snapshot + ResumeWriter.save (to a temporary folder).
- mesh: Pipeline.extract_mesh.
- views: Pipeline.evaluate_views.

On the lead's 7x6x3 m room (320x240, state at frame 382: 382 tracker keyframes, 1522 edges;
load ~20): global_ba 353 -> 2762 MB in dba.linearise, save 351 -> 1334 MB in torch.save's
data.pkl, mesh 350 -> 801 MB in _weld's np.unique, views 365 -> 520 MB. The soak's
scene (160x120, agent 2 at frame 551, 231 tracker keyframes): global_ba 280 -> 752 MB,
save 295 -> 488 MB.
"""

from __future__ import annotations

import argparse
import gc
import shutil
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path


def _rss_mb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) // 1024
    return 0


class PeakSampler:
    """RSS every period_s in a thread; the highest seen and the main thread's stack then."""

    def __init__(self, period_s: float = 0.01):
        self.period_s, self.peak, self.stack = period_s, 0, ""
        self._stop = threading.Event()
        self._main = threading.main_thread().ident
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            r = _rss_mb()
            if r > self.peak:
                frame = sys._current_frames().get(self._main)
                self.peak = r
                self.stack = "".join(traceback.format_stack(frame)[-6:]) if frame else ""
            time.sleep(self.period_s)

    def __enter__(self) -> PeakSampler:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--phases", default="global_ba,save,mesh,views")
    a = ap.parse_args()

    import torch

    from cli.options import LoaderOptions
    from mcnd.agent.checkpoint import ResumeWriter, load_resume, restoring
    from mcnd.agent.pipeline import Pipeline, make_pose_source, setup_torch, trim_heap
    from mcnd.config import load_config

    cfg = load_config(path=a.run / "config.toml")
    seq = LoaderOptions(None, 1, None, None, None).open(a.data)
    setup_torch(1)
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, False))
    path = a.run / "resume" / "state.pt"
    state = load_resume(path, 0, len(seq))
    with restoring(path):
        pipe.restore(state["pipeline"])
    next_frame = state["next_frame"]
    del state
    tr = getattr(pipe.pose_source, "kfs", None) is not None and pipe.pose_source
    tmp = Path(tempfile.mkdtemp(prefix="mcnd_peak_"))
    writer = ResumeWriter(tmp / "state.pt", 30, 0, len(seq), cfg.agent.resume_max_share)

    def global_ba():
        if not any(e.loop for e in tr.edges.values()):
            k = min(k for k in tr.edges if k[0] < k[1])
            e = tr.edges[k]
            e.loop, e.rel = True, tr.G[k[1]] @ torch.linalg.inv(tr.G[k[0]])
        tr._global_solve()

    phases = {
        "global_ba": global_ba,
        "save": lambda: writer.save(next_frame, pipeline=pipe.snapshot()),
        "mesh": pipe.extract_mesh,
        "views": pipe.evaluate_views,
    }
    gc.collect()
    trim_heap()
    n_kf = len(tr.kfs) if tr else 0
    print(f"restored at frame {next_frame}: {n_kf} tracker keyframes, RSS {_rss_mb()} MB")
    for name in a.phases.split(","):
        if name == "global_ba" and not tr:
            print("global_ba: no tracker (GT poses)")
            continue
        gc.collect()
        trim_heap()
        before, t0, w0 = _rss_mb(), time.process_time(), time.perf_counter()
        with PeakSampler() as s:
            out = phases[name]()
        cpu, wall = time.process_time() - t0, time.perf_counter() - w0
        print(
            f"== {name}: RSS {before} -> peak {s.peak} MB, CPU {cpu:.1f} s, wall {wall:.1f} s"
            f"\n{s.stack}"
        )
        del out
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
