"""The linger after the sequence serves peers; it ends once the peers live at its start left."""

from __future__ import annotations

import threading
import time

from mcnd.agent.daemon import Daemon


class _Peers:
    """live() answers `first` on its first call (the linger's start), then `then`."""

    def __init__(self, first: list[int], then: list[int]):
        self.first, self.then, self.calls = first, then, 0

    def live(self) -> list[int]:
        self.calls += 1
        return list(self.first if self.calls == 1 else self.then)


def _daemon(tmp_path, linger_s: float, first: list[int], then: list[int]) -> Daemon:
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=None, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
        linger_s=linger_s,
    )  # fmt: skip
    d.peers = _Peers(first, then)
    return d


def _linger_s(d: Daemon, timeout: float = 20.0) -> float:
    t0 = time.monotonic()
    t = threading.Thread(target=d._linger, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "the linger did not end"
    return time.monotonic() - t0


def test_linger_ends_once_the_peers_it_served_have_left(tmp_path):
    assert _linger_s(_daemon(tmp_path, 600.0, first=[2], then=[])) < 10.0


def test_linger_serves_a_live_peer_to_the_end(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, first=[2], then=[2])) >= 1.0


def test_linger_with_no_peer_at_its_start_waits_for_one(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, first=[], then=[])) >= 1.0


def test_a_stop_signal_ends_the_linger(tmp_path):
    d = _daemon(tmp_path, 600.0, first=[2], then=[2])
    d.stop.set()
    assert _linger_s(d) < 10.0
