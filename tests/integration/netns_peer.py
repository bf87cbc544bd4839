"""One end of the tbf-shaped namespace test (run inside a namespace by test_netns.py).

    python -m tests.integration.netns_peer send LISTEN_EP N_BYTES BUDGET OUT.json
    python -m tests.integration.netns_peer recv CONNECT_EP N_BYTES OUT.json
    python -m tests.integration.netns_peer listen|dial EP LEASE_S OUT.json STOP_FILE

The sender waits for the receiver's liveliness token, pushes N_BYTES in
100 kB messages through a metered Link, and writes its link totals once the
receiver has left; the receiver counts what arrives and leaves when all of
it is in. listen/dial hold a liveliness token and log the other's joins and
leaves (the partition test).
"""

from __future__ import annotations

import json
import sys
import time

from mcnd.net.links import Links, write_json_atomic
from mcnd.net.peers import Peers
from mcnd.net.session import open_session

KEY = "mcnd/nstest/1/to/2/desc"
MSG = 100_000


def send(ep: str, n_bytes: int, budget: float, out: str) -> None:
    with open_session(listen=[ep]) as t:
        peers = Peers(t, "nstest", 1)
        links = Links(t, 1, budget, 64_000)
        deadline = time.monotonic() + 30
        while not peers.is_live(2):
            if time.monotonic() > deadline:
                raise SystemExit("receiver never appeared")
            time.sleep(0.05)
        link = links.get(2)
        for _ in range(n_bytes // MSG):
            link.send("desc", KEY, bytes(MSG))
        link.flush(120)
        deadline = time.monotonic() + 60
        while peers.is_live(2) and time.monotonic() < deadline:
            time.sleep(0.05)
        tot = link.totals()
        write_json_atomic(
            out, {"sent_bytes": tot.sent_bytes, "msgs": tot.channels["desc"].sent_msgs}
        )
        peers.close()
        links.close()


def recv(ep: str, n_bytes: int, out: str) -> None:
    with open_session(connect=[ep]) as t:
        links = Links(t, 2, float("inf"), 1e6)
        got = []

        def on(m):
            p = links.get(1).receive("desc", m)
            if p is not None:
                got.append(len(p))

        t.subscribe(KEY, on)
        peers = Peers(t, "nstest", 2)
        deadline = time.monotonic() + 120
        while sum(got) < n_bytes and time.monotonic() < deadline:
            time.sleep(0.05)
        tot = links.get(1).totals()
        write_json_atomic(out, {"recv_bytes": tot.recv_bytes, "payload": sum(got)})
        peers.close()
        links.close()


def watch(role: str, ep: str, lease_s: float, out: str, stop_file: str) -> None:
    """Hold a token and log peer joins/leaves (t since start) until stop_file exists."""
    import os

    me = 1 if role == "listen" else 2
    kw = {"listen": [ep]} if role == "listen" else {"connect": [ep]}
    t0 = time.monotonic()
    with open_session(lease_s=lease_s, **kw) as t:
        peers = Peers(t, "nstest", me)
        events = []
        while not os.path.exists(stop_file):
            try:
                ev = peers.events.get(timeout=0.05)
            except Exception:
                continue
            events.append([round(time.monotonic() - t0, 3), ev.agent, ev.joined])
            write_json_atomic(out, {"events": events})
        peers.close()


if __name__ == "__main__":
    role = sys.argv[1]
    if role in ("listen", "dial"):
        watch(role, sys.argv[2], float(sys.argv[3]), sys.argv[4], sys.argv[5])
    elif role == "send":
        send(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    else:
        recv(sys.argv[2], int(sys.argv[3]), sys.argv[4])
    print(json.dumps({"role": role, "ok": True}))
