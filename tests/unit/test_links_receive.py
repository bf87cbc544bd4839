"""The receive path of a link under hostile chunk framing: bounded memory, drops by reason,
anti-replay windows, and the drop log's bounded rate."""

from __future__ import annotations

import logging
import math
import threading

import pytest

from mcnd.net.droplog import DropLog
from mcnd.net.links import (
    CHUNK_HEADER,
    Link,
    Links,
    ReassemblyLimits,
    ReassemblyPool,
    SeqWindow,
)
from mcnd.net.memory import MemoryBus, MemoryTransport
from mcnd.net.transport import Message


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def chunk(key: str, mid: int, idx: int, count: int, payload: bytes) -> Message:
    return Message(key, payload, CHUNK_HEADER.pack(mid, idx, count))


def rx_link(**kw) -> Link:
    return Link(MemoryTransport(MemoryBus()), 1, 2, math.inf, 64_000, **kw)


def test_huge_declared_chunk_counts_hold_nothing():
    """The issue's attack: 750 frames claiming 'chunk 0 of 65535' on desc."""
    link = rx_link()
    for mid in range(750):
        assert link.receive("desc", chunk("k/desc", mid, 0, 65535, b"x" * 16_000)) is None
    t = link.totals()
    assert t.drops == {"too_large": 750}
    assert t.partial_msgs == 0 and t.partial_bytes == 0
    link.shutdown()


def test_partials_are_bounded_per_link_and_allocated_as_chunks_arrive():
    clock = Clock()
    limits = ReassemblyLimits(max_partials=4, link_bytes=50_000, total_bytes=10**9, idle_s=5.0)
    link = rx_link(clock=clock, limits=limits)
    # allowed counts (8 MiB / 256 B = 32768 chunks on desc) but only one chunk each
    for mid in range(100):
        link.receive("desc", chunk("k/desc", mid, 0, 30_000, b"y" * 1_000))
    t = link.totals()
    assert t.partial_msgs == 4 and t.partial_bytes == 4_000  # the 4 newest, 1 kB each
    assert t.drops == {"evicted": 96}
    # bytes per link: 20 kB chunks, at most 2 fit in 50 kB
    for mid in range(200, 210):
        link.receive("loop", chunk("k/loop", mid, 0, 3, b"z" * 20_000))
    t = link.totals()
    assert t.partial_bytes <= 50_000
    # idle partials expire
    clock.t = 6.0
    t = link.totals()
    assert t.partial_msgs == 0 and t.partial_bytes == 0
    assert t.drops["expired"] >= 1
    link.shutdown()


def test_total_pool_is_shared_between_links():
    pool = ReassemblyPool(30_000)
    limits = ReassemblyLimits(max_partials=8, link_bytes=10**9, total_bytes=30_000)
    a, b = rx_link(limits=limits, pool=pool), rx_link(limits=limits, pool=pool)
    a.receive("desc", chunk("k/desc", 1, 0, 2, b"a" * 20_000))
    b.receive("desc", chunk("k/desc", 1, 0, 2, b"b" * 20_000))  # does not fit: dropped
    assert b.totals().drops == {"memory_full": 1} and pool.used == 20_000
    # a's message completes and releases its bytes
    assert a.receive("desc", chunk("k/desc", 1, 1, 2, b"a" * 5)) == b"a" * 20_005
    assert pool.used == 0 and pool.peak == 20_005
    for l in (a, b):
        l.shutdown()


def test_good_messages_still_reassemble_between_garbage():
    link = rx_link()
    payload = bytes(range(256)) * 100
    parts = [payload[i : i + 4_000] for i in range(0, len(payload), 4_000)]
    n = len(parts)
    outs = []
    for i, p in enumerate(parts):
        link.receive("desc", chunk("k/desc", 99, 0, 65535, b"bomb"))
        link.receive("desc", Message("k/desc", b"no header"))
        link.receive("desc", chunk("k/desc", 98, 5, 3, b"bad index"))
        if i == 2:
            link.receive("desc", chunk("k/desc", 7, 0, n, parts[0]))  # a duplicate: ignored
        outs.append(link.receive("desc", chunk("k/desc", 7, i, n, p)))  # the real one
    assert outs == [None] * (n - 1) + [payload]
    assert link.receive("desc", chunk("k/desc", 8, 0, 1, b"single")) == b"single"
    # the same id with another count restarts the message (the old one is dropped)
    link.receive("desc", chunk("k/desc", 9, 0, 3, b"a"))
    link.receive("desc", chunk("k/desc", 9, 0, 2, b"b"))
    assert link.receive("desc", chunk("k/desc", 9, 1, 2, b"c")) == b"bc"
    tot = link.totals()
    assert tot.drops == {
        "too_large": n,
        "no_chunk_header": n,
        "bad_chunk_header": n,
        "duplicate_chunk": 1,
        "chunk_mismatch": 1,
    }
    assert tot.partial_msgs == 0
    link.shutdown()


def test_complete_multichunk_message_is_returned_once():
    link = rx_link()
    payload = b"q" * 10_000
    outs = [
        link.receive("loop", chunk("k/loop", 3, i, 3, payload[i * 4000 : (i + 1) * 4000]))
        for i in (2, 0, 1)  # any order
    ]
    assert outs == [None, None, payload]
    assert link.totals().partial_msgs == 0
    link.shutdown()


def test_receive_only_link_has_no_thread_and_links_cap_senders():
    before = threading.active_count()
    links = Links(MemoryTransport(MemoryBus()), 1, math.inf, 64_000, max_links=5)
    for src in range(2, 50):
        links.receive(src, "desc", chunk(f"k/{src}", 1, 0, 1, b"p"))
    assert len(links.all()) == 5
    assert threading.active_count() == before
    assert links.drops.counts(None) == {"too_many_peers": 43}
    links.close()


def test_down_drops_partials_and_resets_sequence_windows():
    link = rx_link()
    link.receive("desc", chunk("k/desc", 1, 0, 2, b"half"))
    assert link.accept_seq("desc", 5) and not link.accept_seq("desc", 5)
    link.down()
    t = link.totals()
    assert t.drops == {"abandoned": 1} and t.partial_bytes == 0
    link.up()
    assert link.accept_seq("desc", 1)  # a restarted peer counts from 1 again
    link.shutdown()


def test_seq_window_drops_replays_and_too_old_accepts_reordering():
    w = SeqWindow(size=64)
    assert [w.accept(s) for s in (1, 2, 3)] == [True, True, True]
    assert not w.accept(2)  # replay
    assert w.accept(10) and w.accept(8) and not w.accept(8)  # reordered, then replayed
    assert w.accept(1000)
    assert not w.accept(1000 - 64)  # outside the window
    assert w.accept(1000 - 63) and not w.accept(1000 - 63)
    assert w.accept(10**15)  # a jump of any size
    assert not w.accept(10)


def test_drop_log_is_rate_bounded_and_counts_exactly(caplog):
    clock = Clock()
    log = DropLog(1, logging.getLogger("t.drops"), interval_s=10.0, max_lines=3, clock=clock)
    with caplog.at_level(logging.WARNING, logger="t.drops"):
        for i in range(10_000):  # 10 000 drops from agent 9 over 5 s
            clock.t = i * 5e-4
            log.note(9, "zstd" if i % 2 else "size", f"msg {i}")
        assert len(caplog.records) == 1  # the first, at once
        assert "a bad message from agent 9" in caplog.records[0].getMessage()
        clock.t = 12.0
        log.flush()
        assert len(caplog.records) == 2
        assert "9999 bad messages from agent 9" in caplog.records[1].getMessage()
        log.flush()  # nothing new
        assert len(caplog.records) == 2
        # many senders at once: at most max_lines lines (+1 shared) per interval
        caplog.clear()
        clock.t = 30.0
        for peer in range(100, 120):
            log.note(peer, "type")
        assert len(caplog.records) == 4
        assert "more senders" in caplog.records[-1].getMessage()
        clock.t = 41.0
        log.flush()  # the next interval: the next 3 held-back senders, and the shared line
        assert len(caplog.records) == 8
    assert log.counts(9) == {"size": 5000, "zstd": 5000}
    assert log.counts(105) == {"type": 1}


def test_limits_must_be_positive():
    for bad in ({"max_partials": 0}, {"link_bytes": 0}, {"total_bytes": -1}, {"idle_s": 0.0}):
        with pytest.raises(ValueError):
            ReassemblyLimits(**bad)
