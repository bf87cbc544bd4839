"""Long live-fuzz run: one daemon, N malformed messages, memory, CPU and log lines measured.

    PYTHONPATH=. .venv/bin/python bench/fuzz.py [--messages 100000] [--rate 2000] [--json OUT]
        [--old-chunk-attack 750]

Starts `mcnd start` (agent 1, tracking, a tiny synthetic sequence replayed at
`--fps` so SLAM runs through the whole attack, long linger) on a loopback
port and, side by side, the same daemon with no attack (the peer: what
the daemon costs anyway). The attacker is a zenoh session on loopback that
puts `--messages` cases of tests/fuzzer.py (every kind, at `--rate` per
second; a valid frame before each replay) as agent 9, then the bad keys
and weights queries. Sampled every 0.5 s from /proc: RSS and CPU time of
both daemons. At the end: messages fuzzed, RSS at start / peak / end of
both, the attacked daemon's CPU share over the attack against the clean
one's, its log lines, and whether every drop was counted by its reason
(peers/agent9.json) and the SLAM trajectory equals the clean run's.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.scaling import proc_sample  # noqa: E402
from mcnd.net.session import free_tcp_ports, open_session  # noqa: E402
from protocol import keys  # noqa: E402
from tests.fuzzer import BAD_QUERIES, Fuzzer, expected_counts  # noqa: E402

CHEAP = [
    "--preset", "cpu",
    "--set", "mapping.iters=2", "--set", "mapping.first_iters=5", "--set", "mapping.rays=256",
    "--set", "mapping.mesh_voxel_m=0.1", "--set", "field.hash_levels=4",
    "--set", "field.hash_log2_size=12", "--set", "field.hash_color_levels=2",
    "--set", "field.hash_color_log2_size=10", "--set", "field.triplane_channels=4",
    "--set", "net.report_period_s=0.5",
]  # fmt: skip


class Sampler(threading.Thread):
    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.samples, self.halt = pid, [], threading.Event()

    def run(self):
        while not self.halt.wait(0.5):
            try:
                self.samples.append((time.monotonic(), *proc_sample(self.pid)))
            except OSError:
                return

    def window(self, t0: float, t1: float) -> tuple[float, float]:
        """(peak RSS MB, CPU share) between t0 and t1."""
        s = [x for x in self.samples if t0 <= x[0] <= t1] or self.samples[-1:]
        return max(x[1] for x in s), (s[-1][2] - s[0][2]) / max(s[-1][0] - s[0][0], 1e-9)


def read_json(p: Path):
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def wait(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise SystemExit(f"timed out waiting for {what}")


def start(data: Path, run: Path, port: int, args) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "cli.main", "start", "--agent", "1", "--data", str(data)]
    cmd += ["--out", str(run), "--listen", f"tcp/127.0.0.1:{port}", "--linger", "600"]
    cmd += CHEAP + ["--set", f"agent.fps={args.fps}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    run.mkdir(parents=True, exist_ok=True)
    log = open(run.parent / f"{run.name}.log", "w")  # noqa: SIM115
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def attack(ep: str, args) -> tuple[list, float, float]:
    fz = Fuzzer("default", target=1, src=9, seed=args.seed)
    cases = []
    with open_session(connect=[ep]) as t:
        wait(lambda: t.tokens("mcnd/default/1/alive"), 60, "the daemon's token")
        t0 = time.monotonic()
        gen = fz.cases(args.messages)
        for i, c in enumerate(gen):
            t.put(c.key, c.payload, c.attachment, channel="desc")
            cases.append(c)
            if args.rate > 0:
                lag = t0 + (i + 1) / args.rate - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        for _ in range(args.old_chunk_attack):
            c = fz.case("huge_chunk_count")
            t.put(c.key, c.payload, c.attachment, channel="desc")
            cases.append(c)
        for k in fz.bad_keys():
            t.put(k, b"junk", None, channel="desc")
        for q in BAD_QUERIES:
            list(t.request(keys.weights_key("default", 1), q, timeout_s=10))
        t1 = time.monotonic()
    return cases, t0, t1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--rate", type=float, default=2000.0, help="puts per second (0: flat out)")
    ap.add_argument("--old-chunk-attack", type=int, default=750, help="extra 'chunk 0 of 65535'")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--fps", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from mcnd.data.synth import SynthSpec, generate

    tmp = Path(tempfile.mkdtemp(prefix="mcnd_fuzz_"))
    generate(tmp / "scene", SynthSpec(agents=1, frames=args.frames, width=160, height=120))
    data = tmp / "scene" / "agent1"
    p_att, p_clean = free_tcp_ports(2)
    runs = {"attacked": tmp / "attacked" / "agent1", "clean": tmp / "clean" / "agent1"}
    procs = {
        "attacked": start(data, tmp / "attacked", p_att, args),
        "clean": start(data, tmp / "clean", p_clean, args),
    }
    try:
        pids = {
            k: wait(lambda k=k: read_json(runs[k] / "status.json"), 300, "status")["pid"]
            for k in runs
        }
        samplers = {k: Sampler(pid) for k, pid in pids.items()}
        for s in samplers.values():
            s.start()
        time.sleep(2.0)
        rss0 = {k: proc_sample(pid)[0] for k, pid in pids.items()}
        cases, t0, t1 = attack(f"tcp/127.0.0.1:{p_att}", args)
        want = expected_counts(cases)
        d = runs["attacked"]

        def counted():
            rec = read_json(d / "peers" / "agent9.json")
            return rec and all(rec["dropped"].get(r, 0) == n for r, n in want.items()) and rec

        t_counted = time.monotonic()
        try:
            rec = wait(counted, 300, "every drop to be counted")
            t_counted = time.monotonic()
        except SystemExit:
            rec = read_json(d / "peers" / "agent9.json")
        rss1 = {k: proc_sample(pid)[0] for k, pid in pids.items()}
        win = {k: s.window(t0, t_counted) for k, s in samplers.items()}
        alive = all(p.poll() is None for p in procs.values())
        for k in runs:
            wait(
                lambda k=k: read_json(runs[k] / "status.json")["state"] == "lingering",
                1800,
                f"{k} SLAM to end",
            )
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        rcs = {k: p.wait(timeout=120) for k, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    log = (tmp / "attacked.log").read_text().splitlines()
    clean_log = (tmp / "clean.log").read_text().splitlines()
    drop_lines = [l for l in log if "dropped" in l and "bad message" in l]
    traj = {k: np.loadtxt(runs[k] / "traj.txt", ndmin=2) for k in runs}
    same = traj["attacked"].shape == traj["clean"].shape and np.allclose(
        traj["attacked"], traj["clean"], atol=1e-6
    )
    ok_counts = all(rec["dropped"].get(r, 0) == n for r, n in want.items())
    dur = t1 - t0
    res = {
        "messages": len(cases),
        "bad_messages": sum(want.values()),
        "attack_s": round(dur, 1),
        "msgs_per_s": round(len(cases) / dur, 1),
        "count_lag_s": round(t_counted - t1, 1),
        "rss_mb": {
            k: {"start": round(rss0[k]), "peak": round(win[k][0]), "end": round(rss1[k])}
            for k in runs
        },
        "cpu_share": {k: round(win[k][1], 3) for k in runs},
        "log_lines": {"attacked": len(log), "clean": len(clean_log), "drop_lines": len(drop_lines)},
        "dropped": rec["dropped"],
        "all_drops_counted": ok_counts,
        "alive_during": alive,
        "exit_codes": rcs,
        "trajectory_unchanged": bool(same),
    }
    print(f"fuzzed {res['messages']} messages ({res['bad_messages']} bad) in {dur:.1f} s")
    print(f"{'':12s} {'attacked':>10s} {'clean':>10s} {'ratio':>7s}")
    for what in ("start", "peak", "end"):
        a, c = res["rss_mb"]["attacked"][what], res["rss_mb"]["clean"][what]
        print(f"RSS {what:8s} {a:8d}MB {c:8d}MB {a / c:7.2f}")
    a, c = res["cpu_share"]["attacked"], res["cpu_share"]["clean"]
    print(f"{'CPU share':12s} {a:10.2f} {c:10.2f} {a / max(c, 1e-9):7.2f}")
    print(f"{'log lines':12s} {len(log):10d} {len(clean_log):10d}")
    print(f"drop summary lines {len(drop_lines)}; every drop counted by reason: {ok_counts};")
    print(f"exit codes {rcs}; trajectory unchanged: {same}")
    print("dropped:", json.dumps(rec["dropped"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0 if ok_counts and alive and same and set(rcs.values()) == {0} else 1


if __name__ == "__main__":
    sys.exit(main())
