"""Counted bytes vs the kernel's on a tbf-shaped link between two network namespaces.

Uses deployments/faults/netns.sh (root, iproute2 with `ip netns` and `tc`);
skipped with the reason where those are missing.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from tests.integration.netutil import NETNS_SH as SCRIPT
from tests.integration.netutil import ROOT, tbf_sent_bytes, wait_for

pytestmark = [pytest.mark.netns, pytest.mark.timeout(180)]


def test_counted_bytes_agree_with_tbf(netns, tmp_path):
    ns, subnet, env = netns, netns.subnet, netns.env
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
    kernel = tbf_sent_bytes(ns("stats").stdout, "a")
    ratio = kernel / sent["sent_bytes"]
    print(
        f"counted {sent['sent_bytes']} B, kernel (tbf on a) {kernel} B, kernel/counted {ratio:.3f}"
    )
    assert recv["payload"] == n_bytes
    assert recv["recv_bytes"] == sent["sent_bytes"]
    assert abs(ratio - 1.0) <= 0.10


def test_partition_drops_peer_within_lease_and_heals(netns, tmp_path):
    if shutil.which("nft") is None:
        pytest.skip("needs nft (apt-get install nftables) to partition the link")
    ns, subnet, env = netns, netns.subnet, netns.env
    lease = 2.0
    ep = f"tcp/{subnet}.1:7448"
    stop = tmp_path / "stop"
    outs = {r: tmp_path / f"{r}.json" for r in ("listen", "dial")}
    procs = [
        subprocess.Popen(
            [
                "bash",
                str(SCRIPT),
                "exec",
                side,
                sys.executable,
                "-m",
                "tests.integration.netns_peer",
                role,
                ep,
                str(lease),
                str(outs[role]),
                str(stop),
            ],
            cwd=ROOT,
            env=env,
        )  # fmt: skip
        for side, role in (("a", "listen"), ("b", "dial"))
    ]

    def events(role):
        try:
            return json.loads(outs[role].read_text())["events"]
        except (OSError, json.JSONDecodeError):
            return []

    try:
        wait_for(lambda: events("listen") and events("dial"), 30, "the two to meet")
        ns("partition")
        t_cut = time.monotonic()
        wait_for(lambda: any(not e[2] for e in events("listen")), 10 * lease, "agent 1 to drop 2")
        dropped_after = time.monotonic() - t_cut
        ns("heal")
        wait_for(lambda: sum(e[2] for e in events("listen")) >= 2, 60, "agent 2 to rejoin")
    finally:
        stop.write_text("")
        for p in procs:
            p.wait(timeout=30)
    print(f"dropped {dropped_after:.1f} s after the partition (lease {lease} s)")
    assert dropped_after <= 2 * lease + 2.0
    assert [e[1:] for e in events("listen")][:3] == [[2, True], [2, False], [2, True]]
