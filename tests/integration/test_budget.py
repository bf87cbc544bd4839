"""Budget adherence of a metered Link between two real zenoh sessions on loopback."""

from __future__ import annotations

import threading

import pytest

from mcnd.net.links import Links
from mcnd.net.session import open_session
from tests.integration.netutil import free_ports, wait_for

pytestmark = pytest.mark.timeout(120)

BUDGET = 100_000.0
BURST = 64_000.0


def test_budget_holds_in_every_5s_window():
    (port,) = free_ports(1)
    ep = f"tcp/127.0.0.1:{port}"
    with (
        open_session(listen=[ep]) as ta,
        open_session(connect=[ep]) as tb,
    ):
        la = Links(ta, 1, BUDGET, BURST)
        lb = Links(tb, 2, float("inf"), 1e6)
        done = threading.Event()
        got = []

        def on(m):
            out = lb.get(1).receive("weights", m)
            if out is not None:
                got.append(len(out))

        tb.subscribe("t/1/to/2/weights", on)
        # wait for the route: a probe on control must arrive
        probes = []
        tb.subscribe("t/probe", lambda m: probes.append(1))
        wait_for(lambda: (ta.put("t/probe", b"x", channel="control"), probes)[1], 10, "route")
        link = la.get(2)
        total = 0
        for _ in range(9):  # 9 x 100 kB: ~9 s at the budget beyond the first burst
            payload = bytes(100_000)
            link.send("weights", "t/1/to/2/weights", payload)
            total += len(payload)
        assert link.flush(60.0)
        wait_for(lambda: len(got) == 9, 20, "all messages received")
        done.set()
        sent = link.totals()
        recv = lb.get(1).totals()
        assert sum(got) == total
        assert recv.recv_bytes == sent.sent_bytes  # both ends count the same bytes
        worst = sent.max_5s_bytes  # the link's own, exact (its series is binned past 10 s)
        bound = 1.05 * BUDGET * 5.0 + BURST
        print(f"max bytes in a 5 s window: {worst:.0f} (bound {bound:.0f}); sent {sent.sent_bytes}")
        assert worst <= bound
        # and the sender used its budget (the window is nearly full)
        assert worst >= 0.8 * BUDGET * 5.0
        assert sent.deferred_bytes > 0
        la.close()
        lb.close()
