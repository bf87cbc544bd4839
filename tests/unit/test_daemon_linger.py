"""The linger after the sequence serves peers; it ends once the peers live at its start left,
or once every peer and this agent hold each other's final state (SlamOver)."""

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
    """Peer 2 left with both sides done: the linger ends at once. Peer 2 left before the
    end of the exchange (killed: it may come back with --resume): the whole linger_s."""
    for parted, linger_s in ((True, 600.0), (False, 1.0)):
        d = _daemon(tmp_path, linger_s, first=[2], then=[])
        d.record(2).joins = 1
        if parted:
            d.endgame.on_slam_over(2, 7, 4, True)
            d.endgame.peer_left(2, True)
        took = _linger_s(d)
        assert (took < 10.0) if parted else (took >= 1.0), (parted, took)


def test_linger_serves_a_live_peer_to_the_end(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, first=[2], then=[2])) >= 1.0


def test_linger_with_no_peer_at_its_start_waits_for_one(tmp_path):
    assert _linger_s(_daemon(tmp_path, 1.0, first=[], then=[])) >= 1.0


def test_a_stop_signal_ends_the_linger(tmp_path):
    d = _daemon(tmp_path, 600.0, first=[2], then=[2])
    d.stop.set()
    assert _linger_s(d) < 10.0


class _Held:
    def __init__(self, version: int):
        self.version = version


class _Loops:
    def __init__(self, settled: bool):
        self.is_settled = settled

    def settled(self, peer: int) -> bool:
        return self.is_settled


def _over_daemon(tmp_path, linger_s, held_w, held_p, peer_done, settled=True):
    """Agent 1, SLAM over (final weights v5, poses v3), peer 2 live throughout; peer 2
    announced its final weights v7 and poses v4 (and `peer_done`); agent 1 holds
    held_w / held_p of them. Returns the daemon and the messages it sent."""
    d = _daemon(tmp_path, linger_s, first=[2], then=[2])
    sent = []
    d._send = lambda peer, msg: sent.append((peer, msg))
    d.loops = _Loops(settled)
    d._final = (5, 3)
    rec = d.record(2)
    rec.weights, rec.pose_version = _Held(held_w), held_p
    d.endgame.on_slam_over(2, 7, 4, peer_done)
    return d, sent


def test_linger_ends_once_every_peer_and_this_agent_hold_the_final_state(tmp_path):
    d, sent = _over_daemon(tmp_path, 600.0, held_w=7, held_p=4, peer_done=True)
    assert _linger_s(d) < 10.0
    ((peer, msg),) = sent  # it told the peer it holds the peer's final state
    assert peer == 2 and (msg.weights_version, msg.pose_version, msg.done) == (5, 3, True)


def test_linger_goes_on_while_either_side_lacks_the_final_state(tmp_path):
    """Not the peer's final weights, not its final poses, a registration not settled, or
    the peer not done: the linger serves its whole length."""
    for held_w, held_p, peer_done, settled in (
        (6, 4, True, True),
        (7, 3, True, True),
        (7, 4, True, False),
        (7, 4, False, True),
    ):
        d, sent = _over_daemon(tmp_path, 1.0, held_w, held_p, peer_done, settled)
        assert _linger_s(d) >= 1.0, (held_w, held_p, peer_done, settled)
        assert [m.done for _, m in sent] == [held_w == 7 and held_p == 4 and settled]


def test_the_peers_done_ends_a_lingering_agent(tmp_path):
    """Lingering, holding the peer's final state: the peer's SlamOver saying done (it now
    holds this agent's) ends the linger; no fixed wait."""
    d, sent = _over_daemon(tmp_path, 600.0, held_w=7, held_p=4, peer_done=False)
    t = threading.Thread(target=d._linger, daemon=True)
    t.start()
    deadline = time.monotonic() + 10.0
    while not sent and time.monotonic() < deadline:  # it has told the peer it is done
        time.sleep(0.01)
    assert sent and sent[0][1].done and t.is_alive()
    d.endgame.on_slam_over(2, 7, 4, True)
    t.join(10.0)
    assert not t.is_alive(), "the linger did not end"


def test_no_linger_once_every_peer_left_with_the_final_state(tmp_path):
    """Peer 2 left while this agent was still writing its outputs: if both sides were
    done when it left, the linger that starts with nobody live ends at once; if this
    agent lacked its final poses, the linger waits its whole length as before."""
    for held_p, parted in ((4, True), (3, False)):
        d, _ = _over_daemon(tmp_path, 1.0 if not parted else 600.0, 7, held_p, True)
        d.peers = _Peers(first=[], then=[])
        d.record(2).joins = 1
        d.endgame.peer_left(2, d._done_with(2))
        took = _linger_s(d)
        assert (took < 10.0) if parted else (took >= 1.0), (held_p, took)


class _RegisteredLoops(_Loops):
    """A LoopManager stand-in whose pair with peer 2 is verified (or not)."""

    def __init__(self, verified: bool):
        super().__init__(settled=True)
        self.is_verified = verified

    def verified(self, peer: int) -> bool:
        return self.is_verified and peer == 2


def _receiver(tmp_path, linger_s, linger_wait_s, verified=True):
    """Agent 1, SLAM over, peer 2 live throughout and still in its sequence (no SlamOver)."""
    d = _daemon(tmp_path, linger_s, first=[2], then=[2])
    d.linger_wait_s = linger_wait_s
    d._send = lambda peer, msg: None
    d.loops = _RegisteredLoops(verified)
    d._final = (5, 3)
    return d


def test_a_registered_peer_still_in_its_sequence_keeps_the_linger_going(tmp_path):
    """The receiver that finishes first: past linger_s it waits for its registered peer's
    final state (here: the SlamOver, then the final weights and poses it announced), and
    ends once it holds them, not at linger_s."""
    d = _receiver(tmp_path, 0.3, 600.0)
    t = threading.Thread(target=d._linger, daemon=True)
    t0 = time.monotonic()
    t.start()
    time.sleep(1.0)
    assert t.is_alive(), "the linger ended before the peer's final state came"
    d.endgame.on_slam_over(2, 7, 4, True)  # the peer's SLAM is over: final v7, poses v4
    time.sleep(0.6)
    assert t.is_alive(), "it ended without the peer's final weights"
    rec = d.record(2)
    rec.weights, rec.pose_version = _Held(7), 4  # pulled
    t.join(10.0)
    assert not t.is_alive() and time.monotonic() - t0 < 10.0


def test_the_wait_for_a_peers_final_state_is_bounded_and_only_for_registered_peers(tmp_path):
    took = _linger_s(_receiver(tmp_path, 0.3, 1.0))  # the peer never ends: linger + the wait
    assert 1.3 <= took < 10.0, took
    took = _linger_s(_receiver(tmp_path, 0.3, 600.0, verified=False))  # no weights travel
    assert 0.3 <= took < 5.0, took


def test_the_agent_that_finishes_last_serves_until_its_peer_holds_its_final_field(tmp_path):
    """Agent 1 holds its registered peer's final state, but the peer has not said done (it
    lacks agent 1's final field): past linger_s agent 1 keeps serving; the peer's
    done ends it."""
    d = _receiver(tmp_path, 0.3, 600.0)
    d.endgame.on_slam_over(2, 7, 4, False)  # the peer is over, and lacks agent 1's field
    rec = d.record(2)
    rec.weights, rec.pose_version = _Held(7), 4
    t = threading.Thread(target=d._linger, daemon=True)
    t.start()
    time.sleep(1.0)
    assert t.is_alive(), "it left before the peer held its final field"
    d.endgame.on_slam_over(2, 7, 4, True)  # the peer pulled it
    t.join(10.0)
    assert not t.is_alive()
