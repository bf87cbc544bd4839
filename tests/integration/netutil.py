"""Helpers for integration tests on loopback: free ports, deadline polling."""

from __future__ import annotations

import time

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
