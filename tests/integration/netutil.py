"""Helpers for integration tests on loopback: free ports, deadline polling."""

from __future__ import annotations

import socket
import time


def free_ports(n: int) -> list[int]:
    """n distinct TCP ports free on 127.0.0.1 right now (the OS picks them)."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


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
