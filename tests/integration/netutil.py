"""Helpers for integration tests: free ports, deadline polling, the network-namespace
harness of deployments/faults/netns.sh (NetNS; the `netns` fixture is in conftest.py)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from mcnd.net.session import free_tcp_ports as free_ports  # noqa: F401


def wait_for(pred, timeout: float, what: str = "condition", interval: float = 0.05):
    """Poll pred() until it is truthy or the deadline passes (then AssertionError)."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


ROOT = Path(__file__).resolve().parents[2]
NETNS_SH = ROOT / "deployments" / "faults" / "netns.sh"


def netns_skip_reason(tools: tuple[str, ...] = ("ip", "tc")) -> str | None:
    """Why namespace tests cannot run here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    for tool in tools:
        if shutil.which(tool) is None:
            pkg = "apt-get install nftables" if tool == "nft" else "iproute2"
            return f"needs {tool} ({pkg})"
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns unavailable: {r.stderr.strip()}"
    return None


@dataclass
class NetNS:
    """Namespaces <prefix>-a (subnet.1) and <prefix>-b (subnet.2); `env` names them for
    netns.sh. `ns(*args)` runs netns.sh; `exec(side)` prefixes a command to run it in a
    side ('a' or 'b'): `ip netns exec` execs it, so the child's pid is the command's."""

    subnet: str
    env: dict

    def __call__(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["bash", str(NETNS_SH), *args], env=self.env, capture_output=True, text=True,
            check=check,
        )  # fmt: skip

    def ip(self, side: str) -> str:
        return f"{self.subnet}.{1 if side == 'a' else 2}"

    def exec(self, side: str) -> list[str]:
        return ["bash", str(NETNS_SH), "exec", side]


def tbf_sent_bytes(stats: str, which: str) -> int:
    """'Sent N bytes' of the qdisc listed after '== <prefix>-<which>' (netns.sh stats)."""
    block = stats.split(f"-{which} (")[1]
    return int(re.search(r"Sent (\d+) bytes", block).group(1))
