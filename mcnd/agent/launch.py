"""N daemons on one machine (`mcnd launch`) and a look at a live swarm (`mcnd status`).

`launch_agents` starts one `mcnd start` process per agent with explicit
loopback endpoints on ports picked now (agent k listens on its own port and
connects to every other), follows each daemon's `status.json`, prints one
progress line per agent when it changes, and waits for all. A daemon that
dies is reported with its exit code and log path; the others go on.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcnd.errors import InputError
from mcnd.fileio import make_dirs
from mcnd.net.links import format_bytes, write_json_atomic


@dataclass
class AgentProc:
    agent: int
    cmd: list[str]
    run_dir: Path
    log_path: Path
    proc: subprocess.Popen | None = None
    rc: int | None = None
    last: str = ""
    last_state: str = ""
    last_print: float = 0.0


@dataclass
class LaunchResult:
    run: Path
    endpoints: dict[int, str]
    exit_codes: dict[int, int]

    @property
    def ok(self) -> bool:
        return all(rc == 0 for rc in self.exit_codes.values())


def agent_data_dirs(data: Path, n: int) -> dict[int, Path]:
    """data/agent1 .. data/agentN (what `mcnd synth --agents N` or `mcnd split` writes)."""
    data = Path(data)
    if not data.is_dir():
        raise InputError(data, "no such folder (expected agent1/ .. agentN/ inside)")
    dirs = {k: data / f"agent{k}" for k in range(1, n + 1)}
    missing = [str(p.name) for p in dirs.values() if not p.is_dir()]
    if missing:
        raise InputError(data, f"missing {', '.join(missing)} (one sequence folder per agent)")
    return dirs


def read_status(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "status.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def progress_line(agent: int, st: dict | None) -> str:
    if st is None:
        return f"agent {agent}: starting"
    peers = ",".join(map(str, st.get("peers", []))) or "-"
    return (
        f"agent {agent}: {st.get('state', '?'):<9} frame {st.get('frame', 0):>4}/{st.get('n_frames', 0):<4}"
        f" kf {st.get('keyframes', 0):>3}  map v{st.get('map_version', 0):<3} peers {peers:<7}"
        f" sent {format_bytes(st.get('sent_bytes', 0)):>9}  recv {format_bytes(st.get('recv_bytes', 0)):>9}"
    )


def launch_agents(
    n: int,
    data: Path,
    run: Path,
    daemon_args: list[str],
    host: str = "127.0.0.1",
    echo: Callable[[str], None] = print,
    poll_s: float = 0.5,
    quiet_s: float = 5.0,
    per_agent_args: Callable[[int], list[str]] | None = None,
    scheme: str = "tcp",
) -> LaunchResult:
    """Start N daemons, follow them to the end; per-agent exit codes.

    per_agent_args(k): extra `mcnd start` arguments of agent k only; scheme: of the
    endpoints (tcp, or tls for a swarm started with `--tls`)."""
    from mcnd.net.session import free_tcp_ports

    if n < 1:
        raise InputError("--agents", "need at least one agent")
    dirs = agent_data_dirs(data, n)
    run = Path(run)
    make_dirs(run)
    ports = free_tcp_ports(n, host)
    endpoints = {k: f"{scheme}/{host}:{ports[k - 1]}" for k in range(1, n + 1)}
    write_json_atomic(run / "endpoints.json", {str(k): ep for k, ep in endpoints.items()})
    procs: list[AgentProc] = []
    for k in range(1, n + 1):
        cmd = [sys.executable, "-m", "cli.main", "start", "--agent", str(k), "--data", str(dirs[k])]
        cmd += ["--out", str(run), "--listen", endpoints[k]]
        for j in range(1, n + 1):
            if j != k:
                cmd += ["--connect", endpoints[j]]
        cmd += ["--set", f"agent.wait_peers={n - 1}"] + list(daemon_args)
        if per_agent_args is not None:
            cmd += per_agent_args(k)
        run_dir = run / f"agent{k}"
        make_dirs(run_dir)
        (run_dir / "status.json").unlink(missing_ok=True)
        procs.append(AgentProc(k, cmd, run_dir, run_dir / "daemon.log"))
    for p in procs:
        log = open(p.log_path, "w")  # noqa: SIM115 - closed when the child exits
        log.write(" ".join(p.cmd) + "\n")
        log.flush()
        p.proc = subprocess.Popen(
            p.cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
        log.close()
        echo(
            f"agent {p.agent}: pid {p.proc.pid}, listening on {endpoints[p.agent]}, log {p.log_path}"
        )

    def stop_all(signum, _frame):
        echo(f"launch: signal {signum}, stopping the daemons")
        for p in procs:
            if p.proc is not None and p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)

    old = {s: signal.signal(s, stop_all) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while any(p.rc is None for p in procs):
            now = time.monotonic()
            for p in procs:
                if p.rc is not None:
                    continue
                rc = p.proc.poll()
                st = read_status(p.run_dir)
                state = st.get("state", "?") if st else "starting"
                key = f"{state} {st.get('frame')} {st.get('keyframes')}" if st else state
                if state != p.last_state or (key != p.last and now - p.last_print >= quiet_s):
                    echo(progress_line(p.agent, st))
                    p.last, p.last_state, p.last_print = key, state, now
                if rc is not None:
                    p.rc = rc
                    if rc == 0:
                        echo(progress_line(p.agent, read_status(p.run_dir)) + "  exit 0")
                    else:
                        echo(f"agent {p.agent}: DIED with exit code {rc}; log {p.log_path}")
                        for tail in _tail(p.log_path, 5):
                            echo(f"  | {tail}")
            time.sleep(poll_s)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return LaunchResult(run, endpoints, {p.agent: int(p.rc) for p in procs})


def _tail(path: Path, n: int) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


@dataclass
class AgentLive:
    agent: int
    stats: object | None  # protocol.messages.LinkStats, None if none arrived in time


def swarm_status(transport, swarm: str, timeout_s: float = 3.0) -> list[AgentLive]:
    """Live agents (liveliness) and the latest link stats each publishes, within timeout_s."""
    import queue

    from protocol import ProtocolError, decode, keys

    got: queue.Queue = queue.Queue()
    sub = transport.subscribe(keys.stats_pattern(swarm), got.put)
    deadline = time.monotonic() + timeout_s
    alive: set[int] = set()
    latest: dict[int, object] = {}
    try:
        while time.monotonic() < deadline:
            for key in transport.tokens(keys.alive_pattern(swarm), timeout_s=min(1.0, timeout_s)):
                try:
                    alive.add(keys.parse_key(key).src)
                except ProtocolError:
                    pass
            while True:
                try:
                    m = got.get(timeout=0.1)
                except queue.Empty:
                    break
                try:
                    env = decode(m.payload, channel="stats")
                except ProtocolError:
                    continue
                latest[env.src] = env.msg
            if alive and alive <= set(latest):
                break
    finally:
        sub.close()
    return [AgentLive(a, latest.get(a)) for a in sorted(alive)]
