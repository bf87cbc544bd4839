"""The linger after the sequence serves peers; it ends once every peer that joined has left."""

from __future__ import annotations

import threading
import time

from mcnd.agent.daemon import Daemon


class _Peers:
    def __init__(self, live: list[int]):
        self.live_ids = live

    def live(self) -> list[int]:
        return list(self.live_ids)


def _daemon(tmp_path, linger_s: float, live: list[int], joined: bool) -> Daemon:
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=None, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
        linger_s=linger_s,
    )  # fmt: skip
    d.peers = _Peers(live)
    if joined:
        d.record(2).joins = 1
    return d


def _linger_s(d: Daemon, timeout: float = 20.0) -> float:
    t0 = time.monotonic()
    t = threading.Thread(target=d._linger, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "the linger did not end"
    return time.monotonic() - t0


def test_linger_ends_once_every_joined_peer_has_left(tmp_path):
    assert _linger_s(_daemon(tmp_path, 600.0, live=[], joined=True)) < 10.0


def test_linger_serves_a_live_peer_to_the_end(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, live=[2], joined=True)) >= 1.0


def test_linger_waits_for_peers_that_never_joined(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, live=[], joined=False)) >= 1.0


def test_a_stop_signal_ends_the_linger(tmp_path):
    d = _daemon(tmp_path, 600.0, live=[2], joined=True)
    d.stop.set()
    assert _linger_s(d) < 10.0
