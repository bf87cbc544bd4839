"""Token bucket arithmetic, rate parsing, and link accounting on the in-memory transport."""

from __future__ import annotations

import math
import queue
import threading
import time

import pytest

from mcnd.errors import InputError
from mcnd.eval.linkreport import max_window_bytes
from mcnd.net.links import (
    CHUNK_HEADER,
    WIRE_OVERHEAD_BYTES,
    Link,
    Links,
    TokenBucket,
    parse_peer_budgets,
    parse_rate,
    parse_size,
)
from mcnd.net.memory import MemoryBus, MemoryTransport, key_matches
from mcnd.net.peers import Peers, restarted
from mcnd.net.transport import Message


def wait_for(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


# ---- token bucket -------------------------------------------------------
def test_bucket_starts_full_and_refills_at_rate():
    b = TokenBucket(1000.0, 500.0, now=0.0)
    assert b.take(500, 0.0)
    assert not b.take(1, 0.0)
    assert b.wait_time(100, 0.0) == pytest.approx(0.1)
    assert b.wait_time(100, 0.05) == pytest.approx(0.05)
    assert b.take(100, 0.1)
    assert b.tokens == pytest.approx(0.0)
    # refill caps at the burst
    b.refill(100.0)
    assert b.tokens == pytest.approx(500.0)


def test_bucket_window_bound():
    """Greedy sender: bytes in any window T <= rate*T + burst."""
    rate, burst, n = 1000.0, 300.0, 120
    b = TokenBucket(rate, burst, now=0.0)
    t, sends = 0.0, []
    for _ in range(200):
        w = b.wait_time(n, t)
        t += w
        assert b.take(n, t)
        sends.append(t)
    for i in range(len(sends)):
        for j in range(i, len(sends)):
            T = sends[j] - sends[i]
            assert (j - i + 1) * n <= rate * T + burst + 1e-6
    # and the long-run rate is the budget
    assert (len(sends) * n - burst) / sends[-1] == pytest.approx(rate, rel=0.01)


def test_bucket_rejects_oversize():
    b = TokenBucket(10.0, 100.0, now=0.0)
    with pytest.raises(ValueError):
        b.wait_time(101, 0.0)


@pytest.mark.parametrize(
    "text, value",
    [
        ("250kB/s", 250_000),
        ("1MB/s", 1_000_000),
        ("100000", 100_000),
        ("2Mbit/s", 250_000),
        ("1MiB/s", 1024**2),
        ("1.5kBps", 1500),
    ],
)
def test_parse_rate(text, value):
    assert parse_rate(text) == pytest.approx(value)


def test_parse_rate_unlimited_and_sizes():
    assert math.isinf(parse_rate("unlimited"))
    assert parse_size("64kB") == 64_000
    assert parse_size("1KiB") == 1024


@pytest.mark.parametrize("text", ["fast", "-1kB/s", "0", "12 parsecs", "", "kB/s"])
def test_parse_rate_bad(text):
    with pytest.raises(InputError, match="--budget"):
        parse_rate(text)


def test_peer_budgets():
    assert parse_peer_budgets(["2=100kB/s@32kB", "3=1MB/s"]) == {
        2: (100_000.0, 32_000.0),
        3: (1_000_000.0, None),
    }
    with pytest.raises(InputError, match="AGENT=RATE"):
        parse_peer_budgets(["x=1kB/s"])


def test_key_matches():
    assert key_matches("mcnd/s/*/to/2/*", "mcnd/s/1/to/2/desc")
    assert not key_matches("mcnd/s/*/to/2/*", "mcnd/s/1/to/3/desc")
    assert key_matches("mcnd/**", "mcnd/s/1/alive")
    assert not key_matches("mcnd/s/*", "mcnd/s/1/alive")


# ---- link accounting on the in-memory transport --------------------------
class Receiver:
    """Agent 2's side: its link to 1 and a subscriber that feeds it."""

    def __init__(self, bus):
        self.t = MemoryTransport(bus, "b")
        self.links = Links(self.t, 2, math.inf, 1e6)
        self.got: queue.Queue = queue.Queue()
        self.t.subscribe("x/1/to/2/*", self.on)

    def on(self, m):
        channel = m.key.rsplit("/", 1)[1]
        out = self.links.get(1).receive(channel, m)
        if out is not None:
            self.got.put((channel, out))


def test_link_counts_bytes_by_channel_and_reassembles():
    bus = MemoryBus()
    a = MemoryTransport(bus, "a")
    rx = Receiver(bus)
    links = Links(a, 1, math.inf, 10_000, chunk_bytes=1000)
    link = links.get(2)
    big = bytes(range(256)) * 10  # 2560 B -> 3 chunks
    assert link.send("weights", "x/1/to/2/weights", big)
    assert link.send("desc", "x/1/to/2/desc", b"d" * 100)
    assert wait_for(lambda: rx.got.qsize() == 2)
    got = dict([rx.got.get(), rx.got.get()])
    assert got == {"weights": big, "desc": b"d" * 100}
    tot = link.totals()
    w = tot.channels["weights"]
    assert w.sent_msgs == 1
    assert w.sent_bytes == 2560 + 3 * (CHUNK_HEADER.size + WIRE_OVERHEAD_BYTES)
    assert tot.channels["desc"].sent_bytes == 100 + CHUNK_HEADER.size + WIRE_OVERHEAD_BYTES
    assert tot.sent_bytes == w.sent_bytes + tot.channels["desc"].sent_bytes
    # what one side sent is what the other counted
    r = rx.links.get(1).totals()
    assert r.recv_bytes == tot.sent_bytes
    assert r.channels["weights"].recv_msgs == 1 and r.channels["desc"].recv_msgs == 1
    assert tot.series[-1][1] == tot.sent_bytes
    assert tot.max_5s_bytes == max_window_bytes(tot.series, 5.0) == tot.sent_bytes
    # without the series (status.json, the stats message): the same counters, no copies
    bare = link.totals(series=False)
    assert bare.series == bare.recv_series == [] and bare.channel_series == {}
    assert bare.sent_bytes == tot.sent_bytes and bare.channels == tot.channels
    assert len(tot.series) > 1 and tot.channel_series  # the full one still has them
    doc = links.report()
    assert doc["links"]["2"]["channels"]["weights"]["sent_bytes"] == w.sent_bytes
    links.close()
    rx.links.close()


def test_priority_order_under_budget():
    """With the bucket empty, a later control message overtakes queued weights."""
    bus = MemoryBus()
    a = MemoryTransport(bus, "a")
    order = []
    a_sub = MemoryTransport(bus, "b")
    a_sub.subscribe("x/**", lambda m: order.append(m.key.rsplit("/", 1)[1]))
    link = Link(a, 1, 2, rate_Bps=20_000, burst_bytes=1100, chunk_bytes=1000)
    for _ in range(3):
        link.send("weights", "x/weights", b"w" * 1000)
    assert wait_for(lambda: order == ["weights"])  # the full bucket lets the first one go
    link.send("desc", "x/desc", b"d" * 10)
    link.send("control", "x/control", b"c" * 10)
    assert wait_for(lambda: len(order) == 5)
    # the first weights chunk went at once (full bucket); the rest waited for tokens
    assert order[0] == "weights"
    assert order[1:3] == ["control", "desc"]
    t = link.totals()
    assert t.deferred_bytes > 0
    # by channel: the two later weights chunks waited, and the urgent messages less long
    assert t.channel_deferred_bytes["weights"] >= 2 * 1000
    assert sum(t.channel_deferred_bytes.values()) == t.deferred_bytes
    assert t.channel_max_delay_s["weights"] > t.channel_max_delay_s["control"]
    assert t.to_json()["channel_deferred_bytes"] == t.channel_deferred_bytes
    link.shutdown()


def test_link_rate_is_enforced():
    bus = MemoryBus()
    a = MemoryTransport(bus, "a")
    times = []
    MemoryTransport(bus, "b").subscribe("x/**", lambda m: times.append(time.monotonic()))
    link = Link(a, 1, 2, rate_Bps=50_000, burst_bytes=5_000, chunk_bytes=4_000)
    t0 = time.monotonic()
    link.send("weights", "x/w", b"z" * 20_000)  # 5 chunks, ~20.4 kB on the wire
    assert link.flush(10.0)
    wire = link.totals().sent_bytes
    # the first burst is free, the rest at the rate
    assert times[-1] - t0 >= (wire - 5_000) / 50_000 * 0.95
    link.shutdown()


def test_down_abandons_queue_and_ends_replies():
    bus = MemoryBus()
    a = MemoryTransport(bus, "a")
    b = MemoryTransport(bus, "b")
    link_a = Link(a, 1, 2, rate_Bps=1_000, burst_bytes=2_000, chunk_bytes=1_500)
    pending = []
    b_link = Link(b, 2, 1, rate_Bps=1_000, burst_bytes=2_000, chunk_bytes=1_500)
    b.serve("x/w", pending.append)
    # a asks b; b's answer is far larger than its budget allows for now
    out = []
    th = threading.Thread(target=lambda: out.extend(link_a.request("x/w", {"since": "0"})))
    th.start()
    assert wait_for(lambda: pending)
    b_link.reply(pending[0], "weights", "x/w", b"q" * 20_000)
    assert wait_for(lambda: b_link.totals().sent_bytes > 0)
    b_link.down()  # a vanished: b stops, and a's query ends
    th.join(timeout=5.0)
    assert not th.is_alive()
    tot = b_link.totals()
    assert tot.abandoned_bytes > 0 and tot.state == "down"
    assert not b_link.send("desc", "x/d", b"1")
    for l in (link_a, b_link):
        l.shutdown()


def test_request_reply_round_trip_counts_both_sides():
    bus = MemoryBus()
    a, b = MemoryTransport(bus, "a"), MemoryTransport(bus, "b")
    la = Link(a, 1, 2, math.inf, 10_000, chunk_bytes=1_000)
    lb = Link(b, 2, 1, math.inf, 10_000, chunk_bytes=1_000)
    seen = []

    def serve(req):
        seen.append(dict(req.params))
        lb.count_received("control", len(req.key))
        lb.reply(req, "weights", req.key, b"W" * 3_500)

    b.serve("x/w", serve)
    replies = list(la.request("x/w", {"since": "3", "for": "1"}, timeout_s=5.0))
    assert replies == [b"W" * 3_500]
    assert seen[0]["since"] == "3" and seen[0]["for"] == "1"
    assert la.totals().channels["weights"].recv_bytes == lb.totals().channels["weights"].sent_bytes
    assert la.totals().channels["control"].sent_msgs == 1
    la.shutdown()
    lb.shutdown()


def test_peers_join_and_leave():
    bus = MemoryBus()
    a, b = MemoryTransport(bus, "a"), MemoryTransport(bus, "b")
    pa = Peers(a, "s", 1)
    pb = Peers(b, "s", 2)
    assert wait_for(lambda: pa.live() == [2] and pb.live() == [1])
    ev = pa.events.get(timeout=1)
    assert (ev.agent, ev.joined) == (2, True)
    b.close()  # like a killed process: its token goes
    ev = pa.events.get(timeout=1)
    assert (ev.agent, ev.joined) == (2, False)
    assert pa.live() == []
    pa.close()


def test_a_restart_is_told_by_the_hello_only_without_a_join_in_between():
    old = {"host": "h", "pid": 10, "started_unix": 100.0}
    new = {"host": "h", "pid": 11, "started_unix": 150.0}
    assert restarted(old, new, since_join=True)  # zenoh showed no leave: the hello tells
    assert not restarted(old, new, since_join=False)  # the joiner's first hello
    assert not restarted(None, new, since_join=True)  # first contact
    assert not restarted(old, dict(old), since_join=True)  # the same process again
    assert not restarted(new, old, since_join=True)  # an older hello replayed
    assert restarted(old, {**old, "host": "h2"}, since_join=True)


def test_per_peer_budget_overrides():
    bus = MemoryBus()
    links = Links(
        MemoryTransport(bus, "a"),
        1,
        250_000,
        64_000,
        overrides=parse_peer_budgets(["2=100kB/s@32kB", "3=1MB/s"]),
    )
    l2, l3, l4 = links.get(2), links.get(3), links.get(4)
    assert (l2.rate, l2.burst) == (100_000, 32_000)
    assert (l3.rate, l3.burst) == (1_000_000, 64_000)
    assert (l4.rate, l4.burst) == (250_000, 64_000)
    assert links.report()["links"]["2"]["budget_Bps"] == 100_000
    links.close()


def test_a_session_close_that_times_out_is_logged_not_raised(caplog):
    """zenoh's close times out while a peer that vanished without a FIN or RST is still
    held (its lease not run out): the daemon must still exit cleanly."""
    from mcnd.net.session import ZenohTransport

    class Session:
        closed = False

        def is_closed(self):
            return self.closed

        def close(self):
            raise RuntimeError("close operation timed out!")

    t = ZenohTransport.__new__(ZenohTransport)
    t.session, t._pubs, t._lock = Session(), {}, threading.Lock()
    t.close()
    assert "close operation timed out" in caplog.text


def test_what_a_stop_leaves_queued_is_counted_apart_from_mid_run_losses():
    """A swarm stopped at once (SIGTERM to every daemon): a peer that leaves while this
    agent is stopping abandons what was still metered out; that is counted in
    stop_abandoned_bytes / stop_incomplete_msgs, abandoned_bytes / incomplete_msgs stay
    the losses of a peer leaving mid-run (test_faults asserts those 0 on a 50 kB/s link)."""
    bus = MemoryBus()
    links = Links(MemoryTransport(bus, "a"), 1, 1_000, 2_000, chunk_bytes=1_500)
    running, stopped = links.get(2), links.get(3)
    for link in (running, stopped):
        assert link.send("weights", "x/w", b"w" * 20_000)  # 20 s at 1 kB/s: stays queued
        link.receive("desc", Message("k/d", b"half", CHUNK_HEADER.pack(1, 0, 2)))
    assert wait_for(lambda: running.totals().sent_bytes > 0 and stopped.totals().sent_bytes > 0)
    running.down()  # peer 2 left mid-run
    links.stopping()  # then this agent began to stop: peer 3 leaves during the stop
    late = links.get(4)  # a link made after the stop began counts its losses as the stop's
    stopped.down()
    a, s = running.totals(), stopped.totals()
    assert a.abandoned_bytes > 15_000 and a.incomplete_msgs == 1
    assert a.stop_abandoned_bytes == 0 and a.stop_incomplete_msgs == 0
    assert s.abandoned_bytes == 0 and s.incomplete_msgs == 0
    assert s.stop_abandoned_bytes > 15_000 and s.stop_incomplete_msgs == 1
    assert s.drops == a.drops == {"abandoned": 1}
    late.down()
    assert not late.send("desc", "x/d", b"1" * 100)  # to a peer gone during the stop
    assert late.totals().stop_abandoned_bytes > 100 and late.totals().abandoned_bytes == 0
    doc = links.report()["links"]["3"]
    assert doc["stop_abandoned_bytes"] == s.stop_abandoned_bytes and doc["abandoned_bytes"] == 0
    links.close()
