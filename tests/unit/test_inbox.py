"""The daemon's bounded inbox (mcnd/net/inbox.py)."""

from __future__ import annotations

import queue
import threading

import pytest

from mcnd.net.inbox import Inbox


def test_a_flooding_peer_is_refused_and_the_others_pass():
    box = Inbox(peer_bytes=1000, total_bytes=2500)
    assert all(box.put_msg(2, "desc", b"x" * 300) for _ in range(3))
    assert not box.put_msg(2, "desc", b"x" * 300)  # 1200 > 1000: agent 2's share is full
    assert box.put_msg(3, "pose", b"y" * 900)  # another peer still gets in
    assert box.held_bytes(2) == 900 and box.held_bytes(3) == 900 and box.held_bytes() == 1800
    assert not box.put_msg(4, "loop", b"z" * 800)  # 2600 > 2500: the total is full
    assert box.refused == 2
    box.put(None)  # events and the stop sentinel always pass
    got = [box.get(timeout=1) for _ in range(5)]
    assert [g[1] if g else g for g in got] == [2, 2, 2, 3, None]  # FIFO
    assert box.held_bytes() == 0 and box.held_bytes(2) == 0 and box.peak_bytes == 1800
    assert box.put_msg(2, "desc", b"x" * 1000)  # taken messages free their bytes
    with pytest.raises(queue.Empty):
        Inbox().get(timeout=0.01)


def test_accounting_holds_under_threads():
    box = Inbox(peer_bytes=10_000, total_bytes=10_000)
    ok = [0, 0]

    def produce(k):
        for _ in range(2000):
            ok[k] += box.put_msg(k, "desc", b"p" * 100)

    def consume():
        while box.get() is not None:
            pass

    c = threading.Thread(target=consume)
    c.start()
    ps = [threading.Thread(target=produce, args=(k,)) for k in (0, 1)]
    for p in ps:
        p.start()
    for p in ps:
        p.join()
    box.put(None)
    c.join(timeout=10)
    assert not c.is_alive()
    assert box.held_bytes() == 0 and box.peak_bytes <= 10_000
    assert ok[0] + ok[1] + box.refused == 4000
