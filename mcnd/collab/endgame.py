"""The end of a swarm run: when an agent whose SLAM is over may stop serving its peers.

After its sequence an agent lingers (serves weight queries and loop checks) so that
its peers get its final field and poses. Each agent tells every live peer, once its
SLAM is over, the versions that are final (protocol SlamOver: weights_version,
pose_version) and whether it holds that peer's final state itself (`done`). With
those, each side knows when the pair has nothing left to exchange:

- it holds the peer's final weights and poses (the versions the peer announced);
- the pair's registration is settled (verified, nothing open, no more checks asked:
  LoopManager.settled), so no check or edge would come later;
- the peer said `done` (it holds this agent's final state, and its side is settled).

Once that holds for every live peer, the linger ends. A peer that left once both sides
were done has parted (it needs nothing more and sends nothing more): with every peer
parted, an agent whose own linger starts after they left ends it at once. Otherwise
(a peer that never said its SLAM was over, or left before), the linger runs its whole
length as before.

    eg = EndGame()
    eg.on_slam_over(peer, msg.weights_version, msg.pose_version, msg.done)
    mine = eg.done_with(peer, held_weights, held_pose, settled)
    if eg.should_send(peer, mine): send SlamOver(final_v, pose_v, done=mine)
    if eg.all_done(live, done_with): end the linger
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class PeerFinal:
    """What a peer announced in its latest SlamOver."""

    weights_version: int  # its final field version (0: no field to pull)
    pose_version: int  # its last PoseUpdates version (0: none)
    done: bool  # it holds this agent's final state and its side of the pair is settled


class EndGame:
    """Per-peer end-of-run state of one agent (thread-safe)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.peers: dict[int, PeerFinal] = {}
        self._sent: dict[int, bool] = {}  # peer -> the `done` last sent to it
        self.parted: set[int] = set()  # peers that left with both sides done

    def on_slam_over(self, peer: int, weights_version: int, pose_version: int, done: bool) -> None:
        """A SlamOver from `peer`."""
        with self.lock:
            self.peers[peer] = PeerFinal(int(weights_version), int(pose_version), bool(done))

    def peer_joined(self, peer: int) -> None:
        """A peer that (re)joined starts afresh: it announces again when over."""
        with self.lock:
            self.peers.pop(peer, None)
            self._sent.pop(peer, None)
            self.parted.discard(peer)

    def peer_left(self, peer: int, done_with: bool) -> None:
        """A peer left; done_with: this agent was done with it (done_with() just before).
        It has parted if it had said done too."""
        with self.lock:
            f = self.peers.pop(peer, None)
            self._sent.pop(peer, None)
            if f is not None and f.done and done_with:
                self.parted.add(peer)
            else:
                self.parted.discard(peer)

    def final_of(self, peer: int) -> PeerFinal | None:
        with self.lock:
            return self.peers.get(peer)

    def pull_due(self, peer: int, held_weights: int) -> bool:
        """The peer's field is final and this agent holds an older version of it."""
        f = self.final_of(peer)
        return f is not None and held_weights < f.weights_version

    def done_with(self, peer: int, held_weights: int, held_pose: int, settled: bool) -> bool:
        """This agent holds the peer's final weights (held_weights: the version held, 0
        none) and poses (held_pose: the latest PoseUpdates version received), and the
        pair's registration is settled."""
        f = self.final_of(peer)
        if f is None or not settled:
            return False
        return held_weights >= f.weights_version and held_pose >= f.pose_version

    def should_send(self, peer: int, done: bool) -> bool:
        """Whether to send `peer` a SlamOver now (this agent's SLAM being over): the first
        one, and again when `done` changed. Marks it sent."""
        with self.lock:
            if self._sent.get(peer) == done:
                return False
            self._sent[peer] = done
            return True

    def all_parted(self, known: list[int]) -> bool:
        """Every peer known (at least one) left with both sides done."""
        with self.lock:
            return bool(known) and all(p in self.parted for p in known)

    def all_done(self, live: list[int], done_with: Callable[[int], bool]) -> bool:
        """Every live peer (at least one) said done, and this agent is done with it."""
        if not live:
            return False
        with self.lock:
            said = all(p in self.peers and self.peers[p].done for p in live)
        return said and all(done_with(p) for p in live)
