"""Counted bytes vs the kernel's on a tbf-shaped link between two network namespaces.

Uses deployments/faults/netns.sh (root, iproute2 with `ip netns` and `tc`);
skipped with the reason where those are missing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deployments" / "faults" / "netns.sh"

pytestmark = [pytest.mark.netns, pytest.mark.timeout(180)]


def _skip_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"needs {tool} (iproute2)"
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns unavailable: {r.stderr.strip()}"
    return None


@pytest.fixture
def netns(tmp_path):
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    env = {
        **os.environ,
        "MCND_NS_PREFIX": f"mt{os.getpid() % 100000}",
        "MCND_NS_SUBNET": f"10.{200 + os.getpid() % 50}.{os.getpid() % 250}",
    }

    def ns(*args, check=True):
        return subprocess.run(
            ["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, check=check
        )

    r = ns("up", check=False)
    if r.returncode != 0:
        ns("down", check=False)
        pytest.skip(f"cannot create namespaces: {r.stderr.strip()}")
    try:
        yield ns, env["MCND_NS_SUBNET"], env
    finally:
        ns("down", check=False)


def _tbf_sent_bytes(stats: str, which: str) -> int:
    """'Sent N bytes' of the qdisc listed after '== <prefix>-<which>'."""
    block = stats.split(f"-{which} (")[1]
    return int(re.search(r"Sent (\d+) bytes", block).group(1))


def test_counted_bytes_agree_with_tbf(netns, tmp_path):
    ns, subnet, env = netns
    ns("shape", "2mbit", "32kbit", "400ms")
    ep = f"tcp/{subnet}.1:7447"
    n_bytes = 1_000_000
    py = sys.executable
    mod = "tests.integration.netns_peer"
    send_out, recv_out = tmp_path / "send.json", tmp_path / "recv.json"
    sender = subprocess.Popen(
        [
            "bash",
            str(SCRIPT),
            "exec",
            "a",
            py,
            "-m",
            mod,
            "send",
            ep,
            str(n_bytes),
            "150000",
            str(send_out),
        ],
        cwd=ROOT,
        env=env,
    )
    receiver = subprocess.Popen(
        ["bash", str(SCRIPT), "exec", "b", py, "-m", mod, "recv", ep, str(n_bytes), str(recv_out)],
        cwd=ROOT,
        env=env,
    )
    assert receiver.wait(timeout=150) == 0
    assert sender.wait(timeout=150) == 0
    sent = json.loads(send_out.read_text())
    recv = json.loads(recv_out.read_text())
    kernel = _tbf_sent_bytes(ns("stats").stdout, "a")
    ratio = kernel / sent["sent_bytes"]
    print(
        f"counted {sent['sent_bytes']} B, kernel (tbf on a) {kernel} B, kernel/counted {ratio:.3f}"
    )
    assert recv["payload"] == n_bytes
    assert recv["recv_bytes"] == sent["sent_bytes"]
    assert abs(ratio - 1.0) <= 0.10
