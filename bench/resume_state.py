"""Size and write time of a resume state (resume/state.pt) as a sequence goes on.

Runs the pipeline with the tracker (preset cpu, the settings given) on a synthetic
sequence, and every `--every` frames times Pipeline.snapshot() + save_state_atomic and
the state's size: what agent.resume_every_s costs.

    PYTHONPATH=$PWD .venv/bin/python bench/resume_state.py --frames 120 --every 30
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    from mcnd.agent import checkpoint as ck
    from mcnd.agent.pipeline import Pipeline, make_pose_source
    from mcnd.config import load_config
    from mcnd.data import open_sequence
    from mcnd.data.synth import SynthSpec, generate

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--every", type=int, default=30)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--set", action="append", default=[], help="config override")
    a = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        spec = SynthSpec(agents=1, frames=a.frames, width=a.width, height=a.height)
        generate(Path(tmp) / "seq", spec)
        seq = open_sequence(Path(tmp) / "seq" / "agent1")
        cfg = load_config("cpu", overrides=a.set)
        torch.manual_seed(0)
        pipe = Pipeline.from_config(
            cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, False)
        )
        print(f"{a.width}x{a.height}, preset cpu {a.set}")
        print("| frames | tracker keyframes | store keyframes | state MB | snapshot+write s |")
        print("|---|---|---|---|---|")
        for i in range(len(seq)):
            pipe.step(seq.frame(i))
            if (i + 1) % a.every == 0 or i + 1 == len(seq):
                t0 = time.perf_counter()
                ck.save_state_atomic(Path(tmp) / "state.pt", {"format": 1, "p": pipe.snapshot()})
                dt = time.perf_counter() - t0
                mb = (Path(tmp) / "state.pt").stat().st_size / 1e6
                n_kf = len(pipe.pose_source.kfs)
                print(f"| {i + 1} | {n_kf} | {len(pipe.store)} | {mb:.1f} | {dt:.2f} |")


if __name__ == "__main__":
    main()
