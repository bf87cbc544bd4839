"""Mapping cost per keyframe over a long run (issue #12 item 3), beside the classical peer.

    .venv/bin/python bench/map_cost.py [--frames 1000] [--scene corridor] [--path loop]
        [--length M] [--size 320x240] [--bin 50] [--threads 1] [--set K=V ...] [--work DIR] [--json OUT]

A synthetic sequence (`mcnd synth`, one agent, kinect noise, seed 0, kept under --work;
by default once around the corridor tour, so new content keeps arriving; --length M: a
corridor M metres long, whose loop needs ~100 frames a metre: ~1000 mapped keyframes at
55 m and 6000 frames), full SLAM on it
(`mcnd run`, the tracker on, --threads torch threads, one BLAS thread), then from the
run's report.json the mapper's CPU seconds of each mapped keyframe (Mapper.map's process
time; the first keyframe excluded) in bins of --bin keyframes: mean CPU s a keyframe,
iterations a keyframe, CPU ms an iteration, and the ratio to the bin that starts at
keyframe 50 (the issue's target: within 1.5x from keyframe 50 on). The classical peer:
Open3D's scalable TSDF integration of every frame at the GT poses (mcnd.mesh.tsdf, one
OpenMP thread per --threads), its CPU ms a frame over the same frame range as each bin,
and the same ratio: how a classical map's cost grows over the same run. Mesh extraction
is not part of either curve. wall/CPU is the mapper's wall over CPU seconds in the bin:
about 1 where it had a core to itself; on a shared machine (2 vCPUs, other benches) the
CPU seconds of a busy bin grow too, so compare bins of like wall/CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Bin:
    kf_from: int  # keyframe index (0 = the run's first mapped keyframe)
    kf_to: int  # exclusive
    frame_from: int
    frame_to: int  # exclusive
    map_cpu_s: float  # mean CPU s a keyframe
    iters: float  # mean mapping iterations a keyframe
    ms_per_iter: float
    ratio: float | None  # map_cpu_s / that of the bin starting at keyframe 50
    peer_ms_per_frame: float | None  # Open3D TSDF integration, same frame range
    peer_ratio: float | None
    wall_per_cpu: float | None = None  # mapper wall s / CPU s: 1 = a core to itself; more: shared


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env else "")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def synth(
    work: Path, scene_kind: str, path: str, frames: int, size: str, length: float = 0.0
) -> Path:
    kind = f"{scene_kind}{length:g}m" if length else scene_kind
    scene = work / f"scene_{kind}_{path}_{frames}_{size}"
    if not (scene / "agent1" / "traj.txt").is_file():
        cmd = [sys.executable, "-m", "cli.main", "synth", str(scene), "--agents", "1"]
        cmd += ["--frames", str(frames), "--size", size, "--scene", scene_kind]
        cmd += ["--noise", "kinect", "--path", path, "--seed", "0"]
        cmd += ["--length", f"{length:g}"] if length else []
        subprocess.run(cmd, check=True, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL)
    return scene


def run_slam(
    scene: Path, out: Path, threads: int, sets: list[str]
) -> tuple[dict, float, float, float]:
    """mcnd run on scene/agent1 -> (report.json, wall s, user+sys CPU s of the run, its
    peak RSS MB: the largest of this process's children so far, i.e. of the run)."""
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "cli.main", "run", "--data", str(scene / "agent1")]
    cmd += ["--out", str(out), "--threads", str(threads), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    # exit 130: the run was interrupted (SIGINT to it, e.g. to stop a long run in time)
    # and wrote what it had done: its report covers the frames until then
    # (SIGINT restored in the child: a bench started in the background with & inherits it
    # ignored, and then the run would not stop on it)
    import signal

    rc = subprocess.run(
        cmd,
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.DEVNULL,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    ).returncode
    if rc not in (0, 130):
        raise subprocess.CalledProcessError(rc, cmd)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return json.loads((out / "report.json").read_text()), wall, cpu, r1.ru_maxrss / 1024


def peer_frame_cpu(seq, voxel: float = 0.02, n: int | None = None) -> list[float]:
    """CPU seconds of Open3D's TSDF integration of each frame at its GT pose (frame reading
    not counted: the time between the fusion's request for a frame and its next request);
    the first n frames (None: all)."""
    from mcnd.mesh.tsdf import tsdf_fusion

    times: list[float] = []

    def frames():
        for i in range(len(seq) if n is None else min(n, len(seq))):
            f = seq.frame(i)
            c0 = time.process_time()
            yield f.rgb, f.depth, f.pose
            times.append(time.process_time() - c0)

    tsdf_fusion(frames(), seq.intrinsics, voxel)
    return times


def bins(per_kf: list[dict], width: int, peer: list[float] | None) -> list[Bin]:
    """Keyframe bins [0, w), [w, 2w), ... of the mapped keyframes (first excluded)."""
    import numpy as np

    later = [k for k in per_kf if not k["first"]]
    out: list[Bin] = []
    for a in range(0, len(later), width):
        ks = later[a : a + width]
        if len(ks) < max(1, width // 2) and out:  # a short tail bin says little
            break
        cpu = float(np.mean([k["map_cpu_s"] for k in ks]))
        it = float(np.mean([k["iters"] for k in ks]))
        f0 = ks[0]["frame"]
        if a + width < len(later):
            f1 = later[a + width]["frame"]
        else:
            f1 = len(peer) if peer else ks[-1]["frame"] + 1
        pm = float(1e3 * np.mean(peer[f0:f1])) if peer and f1 > f0 else None
        wall = [k["map_s"] for k in ks if "map_s" in k]
        share = float(np.sum(wall) / max(sum(k["map_cpu_s"] for k in ks), 1e-9)) if wall else None
        b = Bin(a, a + len(ks), f0, f1, cpu, it, 1e3 * cpu / max(it, 1e-9), None, pm, None, share)
        out.append(b)
    ref = next((b for b in out if b.kf_from >= 50), None)
    for b in out:
        if ref is not None:
            b.ratio = b.map_cpu_s / ref.map_cpu_s
            if b.peer_ms_per_frame is not None and ref.peer_ms_per_frame:
                b.peer_ratio = b.peer_ms_per_frame / ref.peer_ms_per_frame
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--scene", default="corridor", help="room, apartment or corridor")
    ap.add_argument("--path", default="loop", help="loop (room, corridor) or out-and-back")
    ap.add_argument("--length", type=float, default=0.0, help="corridor length (m); 0 = seed's")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--bin", type=int, default=50, help="keyframes a bin")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V")
    ap.add_argument("--no-peer", action="store_true", help="skip the Open3D TSDF rows")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_map_cost"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    # Open3D's OpenMP threads, set before open3d loads: its idle threads spin and their
    # CPU time would count as the peer's integration time
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    sys.path.insert(0, str(ROOT))
    from bench.mapping import fmt
    from mcnd.data import open_sequence

    scene = synth(a.work, a.scene, a.path, a.frames, a.size, a.length)
    load = os.getloadavg()[0]
    rep, wall, cpu, peak_mb = run_slam(scene, a.work / "run", a.threads, a.sets)
    peer = None
    if not a.no_peer:
        import torch

        torch.set_num_threads(a.threads)
        peer = peer_frame_cpu(open_sequence(scene / "agent1"), n=rep["frames"])
    rows = bins(rep["per_keyframe"], a.bin, peer)
    from mcnd.eval.trajectory import ate, read_trajectory

    ate_cm = ate(
        read_trajectory(a.work / "run" / "traj.txt"), read_trajectory(scene / "agent1" / "traj.txt")
    ).rmse_cm
    later = [r for r in rows if r.kf_from >= 50]
    worst = max((r.ratio for r in later if r.ratio is not None), default=None)
    pworst = max((r.peer_ratio for r in later if r.peer_ratio is not None), default=None)
    print(
        f"== {a.scene} ({a.path}), {a.frames} frames {a.size}, {a.threads} thread(s), load {load:.1f}"
        f" before: run{' (interrupted)' if rep['frames'] < a.frames else ''} {wall:.1f} s wall, {cpu:.1f} CPU s, peak RSS {peak_mb:.0f} MB; {rep['keyframes']} mapped keyframes,"
        f" {rep['submaps']} submaps, mesh {rep.get('mesh_s', 0):.1f} s; ATE {ate_cm:.3f} cm,"
        f" PSNR {rep.get('psnr_db', 0):.2f} dB"
    )
    print(
        f"  {'keyframes':>11} {'frames':>11} {'CPU s/kf':>8} {'iters':>6} {'ms/iter':>7}"
        f" {'ratio':>6} {'wall/CPU':>8} | {'TSDF ms/frame':>13} {'ratio':>6}"
    )
    for r in rows:
        print(
            f"  {f'{r.kf_from}-{r.kf_to - 1}':>11} {f'{r.frame_from}-{r.frame_to - 1}':>11}"
            f" {r.map_cpu_s:8.3f} {r.iters:6.1f} {r.ms_per_iter:7.1f} {fmt(r.ratio, '6.2f')}"
            f" {fmt(r.wall_per_cpu, '8.2f')} | {fmt(r.peer_ms_per_frame, '13.2f')} {fmt(r.peer_ratio, '6.2f')}"
        )
    if worst is not None:
        verdict = "flat (within 1.5x)" if worst <= 1.5 else "NOT flat"
        tail = f"; TSDF peer's worst bin {pworst:.2f}x" if pworst is not None else ""
        print(f"  from keyframe 50 on: worst bin {worst:.2f}x the first, {verdict}{tail}")
    else:
        print("  fewer than 50 mapped keyframes: no ratio (run more --frames)")
    if a.json:
        a.json.write_text(
            json.dumps(
                {
                    "scene": a.scene,
                    "frames": a.frames,
                    "frames_run": rep["frames"],  # fewer: the run was interrupted
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "ate_cm": ate_cm,
                    "peak_rss_mb": peak_mb,
                    "keyframes": rep["keyframes"],
                    "submaps": rep["submaps"],
                    "worst_ratio": worst,
                    "peer_worst_ratio": pworst,
                    "bins": [asdict(r) for r in rows],
                },  # fmt: skip
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
