"""Where the time goes: py-spy samples of `mcnd run` (tracker + mapper) and of a 2-daemon
`mcnd launch`, folded into the system's parts.

Each stack sample is given to the first part whose rule matches a frame of
it (rules in PARTS, in order: mesh extraction before mapping, the backward
pass before the forward, ...); a sample in no part is "other Python". With
--idle, samples of threads that wait (locks, queues, sleeps, zenoh
callbacks waiting) are kept and counted as "waiting", which shows threads
waiting on each other; without it py-spy drops idle samples.

    .venv/bin/python bench/profiling.py run    [--frames 100] [--size 320x240] [--rate 50]
    .venv/bin/python bench/profiling.py launch [--frames 100] [--idle] [--linger 5] [--set K=V ...]
    .venv/bin/python bench/profiling.py --folded FILE   # fold an existing py-spy raw file

py-spy (pip install py-spy) must be on PATH or in .venv/bin; it needs
ptrace rights (root, or kernel.yama.ptrace_scope=0). The folded stacks are
kept under --work (open them with any flame-graph tool). Each profile is also folded
by phase (PHASES: what a daemon is doing: SLAM mapping / tracking, the end-of-run
meshes and renders, fusion, threads) and by process (launch: each daemon's share).
Without --idle a sample is a thread on or waiting for a CPU, so on a loaded machine
the shares follow the CPU time and the sample count exceeds it.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (part, regex on one frame "function (file:line)"); first match over the parts wins
PARTS: list[tuple[str, str]] = [
    ("mesh extraction", r"mcnd/mesh/|marching_cubes"),
    ("scoring / eval", r"mcnd/eval/"),
    ("mapping: backward", r"\bbackward \(.*torch/(_tensor|autograd)"),
    ("mapping: hash grid encode", r"mcnd/field/hashgrid"),
    ("mapping: tri-planes, one-blob, MLPs", r"mcnd/field/"),
    ("mapping: ray sampling + compositing", r"mcnd/render/"),
    ("mapping: optimiser step", r"mcnd/mapping/adam"),
    ("mapping: keyframe store", r"mcnd/mapping/keyframes"),
    ("mapping: loop", r"mcnd/mapping/"),
    ("tracking: flow (DIS/LK)", r"mcnd/tracking/flow"),
    ("tracking: DBA", r"mcnd/tracking/dba"),
    ("tracking: loop closure", r"mcnd/tracking/loop"),
    ("tracking: other", r"mcnd/tracking/"),
    ("collab: descriptors", r"mcnd/collab/descriptors"),
    ("collab: registration", r"mcnd/collab/"),
    (
        "weights: snapshot + delta encode",
        r"protocol/deltas|field_state|\bstate \(.*mcnd/field/hybrid",
    ),
    ("wire: msgpack / zstd", r"protocol/codec|zstandard|msgpack"),
    ("net: zenoh + links", r"zenoh|mcnd/net/"),
    ("data loading", r"mcnd/data/|imread|cv2"),
    ("checkpoints / reports", r"mcnd/agent/checkpoint|mcnd/fileio|json"),
    ("start-up imports", r"<module>|_find_and_load"),
    ("waiting (locks, queues, sleeps)", r"\b(wait|sleep|get|acquire|select|poll|join) \("),
]


# (phase, substrings of a frame "function (file:line)"); first match over the phases wins.
# Where a daemon's time goes by what it is doing (the parts above say in which code).
PHASES: list[tuple[str, tuple[str, ...]]] = [
    ("end: own mesh.ply", ("Pipeline.extract_mesh",)),
    ("end: rendered keyframes (PSNR)", ("Pipeline.evaluate_views", "write_renders")),
    ("end: other outputs", ("Pipeline.write_outputs",)),
    ("end: global_mesh.ply", ("write_global_mesh",)),
    ("fusion rounds", ("Daemon._fuse",)),
    ("resume state", ("_save_resume_state",)),
    ("keyframe: descriptor", ("describe (",)),
    ("keyframe: loop-check features", ("extract_features",)),
    ("keyframe: other", ("Daemon._on_keyframe",)),
    ("SLAM: mapping", ("Pipeline._map",)),
    ("SLAM: tracking", ("Pipeline._track",)),
    ("SLAM: other", ("Pipeline.step",)),
    ("loop thread (registration)", ("_loop_loop",)),
    ("net thread + zenoh callbacks", ("_net_loop", "_on_message", "_on_sample")),
    ("weights: serve + pull", ("_on_weights_query", "_weights_loop", "_pull_weights")),
    ("report thread (json files)", ("_report_loop",)),
    ("imports", ("_find_and_load",)),
    ("main thread waiting", ("Thread.join",)),
]


def _stacks(raw: Path):
    """py-spy raw (collapsed) lines -> (frames of the stack, samples) pairs."""
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if n.isdigit():
            yield stack.split(";"), int(n)


def fold_phases(raw: Path) -> tuple[Counter, Counter, int]:
    """py-spy raw stacks -> (samples per phase, samples per process, total); a process is
    named by its `--agent K` (a daemon) or 'launcher'."""
    phases: Counter = Counter()
    procs: Counter = Counter()
    total = 0
    for frames, n in _stacks(raw):
        total += n
        agent = re.search(r"--agent (\d+)", frames[1] if len(frames) > 1 else "")
        procs[f"agent {agent.group(1)}" if agent else "launcher / other"] += n
        for name, keys in PHASES:
            if any(k in f for f in frames for k in keys):
                phases[name] += n
                break
        else:
            phases["other"] += n
    return phases, procs, total


def print_phases(phases: Counter, procs: Counter, total: int) -> None:
    print(f"\n  by phase{'':<28}{'samples':>9}{'share':>8}")
    for name, n in phases.most_common():
        print(f"  {name:<36}{n:>9}{100 * n / max(total, 1):>7.1f}%")
    print(
        "  by process: "
        + ", ".join(f"{k} {100 * v / max(total, 1):.1f}%" for k, v in sorted(procs.items()))
    )


def fold(raw: Path) -> tuple[Counter, Counter, int]:
    """py-spy raw (collapsed) stacks -> (samples per part, per leaf function, total)."""
    rules = [(name, re.compile(rx)) for name, rx in PARTS]
    parts: Counter = Counter()
    leaves: Counter = Counter()
    total = 0
    for frames, n in _stacks(raw):
        total += n
        leaves[frames[-1]] += n
        for name, rx in rules:
            if any(rx.search(f) for f in frames):
                parts[name] += n
                break
        else:
            parts["other Python"] += n
    return parts, leaves, total


def print_profile(title: str, parts: Counter, leaves: Counter, total: int, top: int = 15) -> None:
    print(f"\n== {title}: {total} samples")
    print(f"  {'part':<36}{'samples':>9}{'share':>8}")
    for name, n in parts.most_common():
        print(f"  {name:<36}{n:>9}{100 * n / max(total, 1):>7.1f}%")
    print(f"\n  top {top} leaf functions (self time)")
    for f, n in leaves.most_common(top):
        print(f"  {100 * n / max(total, 1):>6.1f}%  {f[:110]}")


def _py_spy() -> str:
    for cand in (ROOT / ".venv" / "bin" / "py-spy", shutil.which("py-spy")):
        if cand and Path(cand).exists():
            return str(cand)
    sys.exit("error: py-spy not found (pip install py-spy)")


def _mcnd() -> str:
    return str(ROOT / ".venv" / "bin" / "mcnd")


def record(cmd: list[str], out: Path, rate: int, idle: bool) -> float:
    args = [_py_spy(), "record", "--format", "raw", "--rate", str(rate), "--subprocesses"]
    args += ["--nonblocking", "-o", str(out)] + (["--idle"] if idle else []) + ["--", *cmd]
    t0 = time.perf_counter()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("target", nargs="?", choices=["run", "launch"], default="run")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--rate", type=int, default=50, help="samples per second")
    ap.add_argument("--idle", action="store_true", help="keep idle samples (waiting threads)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_profile"))
    ap.add_argument("--folded", type=Path, help="only fold this py-spy raw file")
    ap.add_argument("--linger", type=float, default=5.0, help="launch: --linger")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V",
                    help="launch: config keys for the daemons (e.g. scripts/demo.sh's)")  # fmt: skip
    a = ap.parse_args()
    if a.folded:
        print_profile(str(a.folded), *fold(a.folded))
        print_phases(*fold_phases(a.folded))
        return
    a.work.mkdir(parents=True, exist_ok=True)
    scene = a.work / f"scene_{a.frames}_{a.size}"
    if not (scene / "agent2").is_dir():
        subprocess.run(
            [
                _mcnd(),
                "synth",
                str(scene),
                "--agents",
                "2",
                "--frames",
                str(a.frames),
                "--size",
                a.size,
                "--noise",
                "kinect",
                "--seed",
                "0",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    raw = a.work / f"{a.target}.txt"
    if a.target == "run":
        cmd = [
            _mcnd(),
            "run",
            "--data",
            str(scene / "agent1"),
            "--out",
            str(a.work / "run"),
            "--quiet",
        ]
    else:
        shutil.rmtree(a.work / "swarm", ignore_errors=True)
        cmd = [
            _mcnd(),
            "launch",
            "--agents",
            "2",
            "--data",
            str(scene),
            "--out",
            str(a.work / "swarm"),
            "--linger",
            str(a.linger),
        ]
        for kv in a.sets:
            cmd += ["--set", kv]
    wall = record(cmd, raw, a.rate, a.idle)
    print(f"{' '.join(cmd)}\n  wall {wall:.1f} s, {a.frames} frames; folded stacks: {raw}")
    print_profile(f"mcnd {a.target}", *fold(raw))
    print_phases(*fold_phases(raw))


if __name__ == "__main__":
    main()
