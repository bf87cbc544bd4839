"""Scaling: 1, 2, 4 agent daemons on this machine (issue #12 item 3).

    .venv/bin/python bench/scaling.py [--agents 1,2,4] [--frames 100] [--size 320x240]
        [--budget 250kB/s] [--linger 5] [--set K=V ...] [--work DIR] [--json OUT]

For each swarm size N: a synthetic room with N agents (`mcnd synth`, kinect noise,
seed 0; kept under --work for the next run), `mcnd launch --agents N` on loopback,
then per agent, from its status.json and links.json: frames a second over its SLAM
loop (slam_s: waiting for peers, the end-of-run mesh and the linger excluded), CPU
seconds and share of the launch's wall time, peak RSS, bytes sent on each link, and
the own-frame ATE against the GT. The issue's sizes are options (--frames 300; the
1000-frame per-keyframe mapping cost is not measured here). A swarm "starves" an
agent when its fps is under half the fastest agent's (the issue's 2x rule).
Run it on a quiet machine and give the load (it is printed) with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _mcnd() -> list[str]:
    return [sys.executable, "-m", "cli.main"]


def _env() -> dict:
    env = dict(os.environ)  # this checkout's code, also for the daemons launch starts
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env else "")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def proc_sample(pid: int) -> tuple[float, float]:
    """(RSS MB, CPU seconds user+system) of a process, from /proc (OSError once it is gone)."""
    from mcnd.agent.pipeline import rss_mb

    rss = rss_mb(pid)
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return rss, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def synth(work: Path, n: int, frames: int, size: str) -> Path:
    scene = work / f"scene_{n}x{frames}_{size}"
    if not (scene / f"agent{n}" / "traj.txt").is_file():
        cmd = _mcnd() + ["synth", str(scene), "--agents", str(n), "--frames", str(frames)]
        cmd += ["--size", size, "--noise", "kinect", "--seed", "0"]
        subprocess.run(cmd, check=True, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL)
    return scene


def run_swarm(
    scene: Path,
    out: Path,
    n: int,
    budget: str,
    linger: float,
    sets: list[str],
    watch: Callable[[subprocess.Popen], None] | None = None,
    extra: list[str] = (),
):
    """mcnd launch; (wall seconds, load average before, exit code).

    watch(proc), if given, runs while the launch does (it returns once proc has ended,
    bench/soak.py samples the daemons there); extra: more `mcnd launch` arguments."""
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    cmd = _mcnd() + ["launch", "--agents", str(n), "--data", str(scene), "--out", str(out)]
    cmd += ["--budget", budget, "--linger", str(linger), *extra]
    for s in sets:
        cmd += ["--set", s]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with open(launch_log(out), "w") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=log, stderr=subprocess.STDOUT)
        if watch is not None:
            watch(proc)
        rc = proc.wait()
    return time.perf_counter() - t0, load, rc


def launch_log(out: Path) -> Path:
    return out.parent / f"{out.name}.launch.log"


def agent_rows(scene: Path, out: Path, n: int, wall: float) -> list[dict]:
    from mcnd.eval.trajectory import ate, read_trajectory

    rows = []
    for k in range(1, n + 1):
        d = out / f"agent{k}"
        st = json.loads((d / "status.json").read_text())
        links = json.loads((d / "links.json").read_text()).get("links", {})
        try:
            a = ate(
                read_trajectory(d / "traj.txt"), read_trajectory(scene / f"agent{k}" / "traj.txt")
            )
            ate_cm = a.rmse_cm
        except Exception:
            ate_cm = None
        slam_s = st.get("slam_s")
        rows.append(
            {
                "agent": k,
                "state": st.get("state"),
                "frames": st.get("frame"),
                "keyframes": st.get("keyframes"),
                "slam_s": slam_s,
                "fps": (st["frame"] / slam_s) if slam_s else None,
                "cpu_s": st.get("cpu_s"),
                "cpu_share": (st["cpu_s"] / wall) if st.get("cpu_s") else None,
                "max_rss_mb": st.get("max_rss_mb"),
                "sent_bytes": {p: v["sent_bytes"] for p, v in sorted(links.items())},
                "ate_cm": ate_cm,
                "registered": (st.get("global_frame") or {}).get("component"),
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", default="1,2,4", help="swarm sizes, comma-separated")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--budget", default="250kB/s")
    ap.add_argument("--linger", type=float, default=5.0)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_scaling"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    results = []
    for n in [int(x) for x in a.agents.split(",") if x]:
        scene = synth(a.work, n, a.frames, a.size)
        out = a.work / f"swarm_{n}"
        wall, load, rc = run_swarm(scene, out, n, a.budget, a.linger, a.sets)
        rows = agent_rows(scene, out, n, wall)
        fps = [r["fps"] for r in rows if r["fps"]]
        starved = bool(fps) and min(fps) < 0.5 * max(fps)
        results.append({"agents": n, "wall_s": wall, "load": load, "rc": rc, "rows": rows,
                        "starved": starved})  # fmt: skip
        print(f"\n== {n} agent(s), {a.frames} frames {a.size} each: launch {wall:.1f} s wall"
              f" (load {load:.1f} before), exit {rc}{', an agent STARVES' if starved else ''}")  # fmt: skip
        print(f"  {'agent':>5} {'state':>6} {'frames':>6} {'kf':>4} {'slam s':>7} {'fps':>5}"
              f" {'CPU s':>6} {'CPU %':>6} {'RSS MB':>7} {'ATE cm':>7}  sent per link")  # fmt: skip
        for r in rows:
            sent = ", ".join(f"->{p} {b / 1e3:.0f} kB" for p, b in r["sent_bytes"].items()) or "-"

            def f(x, spec):
                return format(x, spec) if x is not None else "-"

            print(
                f"  {r['agent']:>5} {str(r['state'])[:6]:>6} {r['frames']:>6} {r['keyframes']:>4}"
                f" {f(r['slam_s'], '7.1f')} {f(r['fps'], '5.2f')} {f(r['cpu_s'], '6.1f')}"
                f" {f(r['cpu_share'] and 100 * r['cpu_share'], '6.1f')}"
                f" {f(r['max_rss_mb'], '7.0f')} {f(r['ate_cm'], '7.3f')}  {sent}"
            )
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
