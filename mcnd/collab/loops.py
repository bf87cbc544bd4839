"""Inter-agent loop closure of one agent, as a message-in / messages-out state machine.

No network here: the daemon feeds it its own keyframes, its peers'
descriptors, the loop-channel messages it receives and the clock; it
returns the messages to send, as ``(peer, message)`` pairs. The exchange
(protocol/SPEC.md, "Loop channel"):

    candidate (overlap.py) -> loop_req -> check_pkt -> verify (checkpacket.py)
      -> align_res -> loop_ack; both ends add the edge; frame_ann to everyone

- one open registration per pair at a time: an agent asks a peer only
  while it has no request of its own open with that peer, and a request
  that crosses one of the receiver's own is answered only by the lower
  agent id (the higher id drops its own and serves);
- idempotent: a repeated loop_req gets the same (cached) packet, a repeated
  align_res is acknowledged again and not re-applied;
- retried: an unanswered loop_req or unacknowledged align_res is resent
  every ``retry_s``, at most ``max_tries`` times, then abandoned (counted);
- a peer that leaves abandons what was open with it;
- a check packet nobody asked for, or one that fails the check, is counted
  and nothing is applied.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mcnd.collab.checkpacket import (
    CheckThresholds,
    KeyframeFeatures,
    from_packet,
    to_packet,
    verify_pair,
)
from mcnd.collab.frames import AgentFrameGraph, FrameSolution, InterAgentEdge
from mcnd.collab.overlap import OverlapParams, find_candidates
from mcnd.types import Intrinsics


@dataclass
class LoopParams:
    """retry_s, max_tries: of loop_req and align_res; max_checks: geometric checks a
    pair may make in all, both directions together (caps the pair's loop traffic:
    about 15-18 kB a check at 320x240); kfs_per_check: the checks are
    earned as keyframes arrive, 1 + min(own, peer keyframes) // kfs_per_check so far,
    so a pair whose overlap comes late still has checks left, plus one more every
    check_every_s (0: never) so a pair is not stuck once keyframes stop; for a sequence
    of known length (the manager's `progress`) no more than an even share of its
    progress while it runs, and time counts only once it is over; suppress_kf: after a
    check of (i, j), pairs within this many keyframes of it on both sides are not
    asked (they show the same places); enough_edges: a pair with this many accepted
    edges asks for no more; announce_eps_m: a change of T own -> global that is
    announced again; guide_m, guide_deg: once a pair is registered, keyframe pairs
    whose cameras are this close, with axes this close, are checked first.

    Memory bounds (a long run): max_peer_keyframes: a peer's keyframe descriptors held
    (PeerDescriptors); past it the oldest half of them is thinned to every second one,
    so the whole history stays searchable at a coarser spacing (neighbouring keyframes
    overlap) and the latest are all kept; kept_features: own keyframes' check features
    computed by features_of and kept (least recently used dropped first; a dropped
    one is computed again, from the same frame, if a check needs it again)."""

    retry_s: float = 2.0
    max_tries: int = 5
    max_checks: int = 12
    kfs_per_check: int = 4
    check_every_s: float = 10.0
    suppress_kf: int = 2
    guide_m: float = 0.5
    guide_deg: float = 60.0
    enough_edges: int = 4
    announce_eps_m: float = 0.001
    overlap: OverlapParams = field(default_factory=OverlapParams)
    thresholds: CheckThresholds = field(default_factory=CheckThresholds)
    max_peer_keyframes: int = 4000
    kept_features: int = 48


@dataclass
class LoopCounts:
    """What the loop channel did, for status.json and the link reports."""

    requests_sent: int = 0
    idle: dict = field(default_factory=dict)  # ticks that asked for no check, by reason
    request_retries: int = 0
    packets_served: int = 0
    packets_resent: int = 0
    checks: int = 0
    accepted: int = 0
    rejected: int = 0
    unsolicited: int = 0
    results_received: int = 0
    results_applied: int = 0
    results_forged: int = 0
    timeouts: int = 0
    abandoned: int = 0
    announcements_sent: int = 0
    announcements_received: int = 0
    first_accept_s: float | None = None
    reject_reasons: dict[str, int] = field(default_factory=dict)
    features_dropped: int = 0  # computed check features dropped (LoopParams.kept_features)


@dataclass
class _Open:
    """A registration this agent started with `peer`."""

    request_id: int
    my_kf: int
    peer_kf: int
    score: float
    sent_at: float
    tries: int = 1
    result: object | None = None  # the AlignmentResult once sent, until acknowledged


class PeerDescriptors:
    """One peer's keyframe descriptors as rows of one array (grown by doubling) and their
    ids, not a dict of one array each (an array object a peer keyframe, held for the
    run); `stacked()` gives the (ids, rows) in id order the candidate search takes
    (np.stack'ed anew from the dict at every search before). Dict-like reads: len, in,
    iteration over the ids, [id] -> its row. At most `cap` rows (0: no cap): past it the
    oldest half is thinned to every second keyframe (LoopParams.max_peer_keyframes)."""

    __slots__ = ("ids", "rows", "n", "_pos", "cap", "thinned")

    def __init__(self, cap: int = 0):
        self.ids, self.rows, self.n = np.zeros(0, np.int64), None, 0
        self._pos: dict[int, int] = {}
        self.cap, self.thinned = int(cap), 0

    def __len__(self) -> int:
        return self.n

    def __contains__(self, k) -> bool:
        return int(k) in self._pos

    def __iter__(self):
        return iter(self.ids[: self.n].tolist())

    def __getitem__(self, k) -> np.ndarray:
        return self.rows[self._pos[int(k)]]

    def update(self, descs: dict) -> None:
        for k, d in descs.items():
            d = np.asarray(d)
            if self.rows is None:
                self.rows = np.zeros((16, *d.shape), d.dtype)
                self.ids = np.zeros(16, np.int64)
            i = self._pos.get(int(k))
            if i is None:
                if self.n == len(self.ids):
                    cap = 2 * self.n
                    self.ids = np.resize(self.ids, cap)
                    self.rows = np.concatenate([self.rows, np.zeros_like(self.rows)])
                i = self._pos[int(k)] = self.n
                self.ids[i] = int(k)
                self.n += 1
            self.rows[i] = d
        if self.cap and self.n > self.cap:
            self._thin()

    def _thin(self) -> None:
        """Keep every second of the oldest half (by id) and all of the newer half."""
        order = np.argsort(self.ids[: self.n], kind="stable")
        half = self.n // 2
        keep = np.concatenate([order[:half][::2], order[half:]])
        keep.sort()  # rows keep their arrival order
        self.thinned += self.n - len(keep)
        self.ids[: len(keep)] = self.ids[keep]
        self.rows[: len(keep)] = self.rows[keep]
        self.n = len(keep)
        self._pos = {int(k): i for i, k in enumerate(self.ids[: self.n].tolist())}

    def arrays(self) -> list[np.ndarray]:
        """The arrays held (rows and ids as reserved: their capacity, not only n), for a
        memory count."""
        return [a for a in (self.ids, self.rows) if a is not None]

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids in increasing order, their rows): a copy, safe outside the lock."""
        order = np.argsort(self.ids[: self.n], kind="stable")
        return self.ids[order], self.rows[order]


class LoopManager:
    """Inter-agent loop closure for agent `agent` (thread-safe; see the module doc).

    pose_of(kf_id) -> (4, 4) current camera-to-world pose of an own keyframe
    (own frame) or None; it is called under this manager's lock, so it must not wait
    on a lock its caller may hold while calling the manager; intrinsics: of the own keyframes; clock: seconds.
    features_of(kf_id) -> KeyframeFeatures of an own keyframe or None (unreadable):
    the check features of keyframes added without them, computed when a check first
    needs them (serving a peer's request, or checking a peer's packet) and then kept;
    called under this manager's lock like pose_of. A few keyframes of a sequence are
    ever checked, so this spares the SIFT of the others. None: only keyframes added
    with their features take part.
    """

    def __init__(
        self,
        agent: int,
        intrinsics: Intrinsics,
        pose_of: Callable[[int], np.ndarray | None],
        params: LoopParams,
        clock: Callable[[], float],
        seed: int = 0,
        progress: Callable[[], float | None] | None = None,
        features_of: Callable[[int], KeyframeFeatures | None] | None = None,
    ):
        self.agent, self.intrinsics, self.pose_of = agent, intrinsics, pose_of
        self.features_of = features_of
        self.p, self.clock = params, clock
        self.progress = progress  # () -> share of the own sequence done (None: unknown)
        self.t0 = clock()
        self.rng = np.random.default_rng(seed)
        self.lock = threading.RLock()
        self.graph = AgentFrameGraph()
        self.counts = LoopCounts()
        self._own_ids: list[int] = []
        self._own_desc: dict[int, np.ndarray] = {}
        self._own_feats: dict[int, KeyframeFeatures] = {}  # given or computed (features_of)
        self._peer_desc: dict[int, PeerDescriptors] = {}
        self._given: set[int] = set()  # own keyframes whose features were given (kept)
        self._peer_pose: dict[int, dict[int, np.ndarray]] = {}
        self._live: set[int] = set()
        self._open: dict[int, _Open] = {}
        self._tried: dict[int, set[tuple[int, int]]] = {}
        self._served: dict[tuple[int, int], object] = {}  # (peer, request_id) -> CheckPacket
        self._served_n: dict[int, int] = {}  # checks the peer asked of this agent, in all
        self._results_seen: set[tuple[int, int]] = set()
        self._next_id = 0
        self._ann_version = 0
        self._ann_seen: dict[int, int] = {}
        self._announced: FrameSolution | None = None
        self.solution = self.graph.solve(agent)
        self.log: list[dict] = []  # one entry per check, for the reports
        self.verified_s: dict[int, float] = {}  # peer -> when the pair was first verified
        self._accepted_s: dict[tuple[int, int, int, int], float] = {}  # edge key -> when
        # own edges (this agent at one end), by key, oriented a < b: the camera-level
        # measurement (b's camera -> a's camera) as checked and as refined; T_ab is
        # re-derived from it and the latest keyframe poses of both ends (_rederive)
        self._cam_check: dict[tuple[int, int, int, int], np.ndarray] = {}
        self._cam: dict[tuple[int, int, int, int], np.ndarray] = {}
        self.refined: dict[tuple[int, int, int, int], dict] = {}  # key -> RefineResult json

    def held_arrays(self) -> list[np.ndarray]:
        """The arrays this manager holds for its checks, for a memory count: the own
        keyframes' descriptors and check features, the peers' descriptors and keyframe
        poses."""
        with self.lock:
            out = list(self._own_desc.values())
            for f in self._own_feats.values():
                out += [a for a in vars(f).values() if isinstance(a, np.ndarray)]
            for d in self._peer_desc.values():
                out += d.arrays()
            out += [T for poses in self._peer_pose.values() for T in poses.values()]
            return out

    # ------------------------------------------------------------------ inputs
    def add_own_keyframe(
        self, kf_id: int, desc: np.ndarray, feats: KeyframeFeatures | None = None
    ) -> None:
        """An own keyframe's descriptor and check features (None: from features_of when
        a check needs them)."""
        with self.lock:
            if kf_id not in self._own_desc:
                self._own_ids.append(kf_id)
            self._own_desc[kf_id] = np.asarray(desc)
            if feats is not None:
                self._own_feats[kf_id] = feats
                self._given.add(kf_id)
            else:
                self._own_feats.pop(kf_id, None)  # a re-added keyframe: computed afresh
                self._given.discard(kf_id)

    def _features(self, kf_id: int) -> KeyframeFeatures | None:
        """Check features of an own keyframe: as given, else computed by features_of and
        kept, at most p.kept_features of those (least recently used dropped first)."""
        f = self._own_feats.get(kf_id)
        if f is not None and kf_id not in self._given:
            self._own_feats[kf_id] = self._own_feats.pop(kf_id)  # most recently used: last
        if f is None and self.features_of is not None and kf_id in self._own_desc:
            f = self.features_of(kf_id)
            if f is not None:
                self._own_feats[kf_id] = f
                computed = [k for k in self._own_feats if k not in self._given]
                for k in computed[: max(len(computed) - max(self.p.kept_features, 1), 0)]:
                    del self._own_feats[k]
                    self.counts.features_dropped += 1
        return f

    def _checkable(self, kf_id: int) -> bool:
        return kf_id in self._own_feats or self.features_of is not None

    def add_peer_keyframes(
        self,
        peer: int,
        descs: dict[int, np.ndarray],
        poses: dict[int, np.ndarray] | None = None,
    ) -> None:
        """Peer keyframe descriptors and (optionally) their poses in the peer's frame."""
        with self.lock:
            pd = self._peer_desc.get(peer)
            if pd is None:
                pd = self._peer_desc[peer] = PeerDescriptors(self.p.max_peer_keyframes)
            pd.update(descs)
            if poses:
                self.set_peer_poses(peer, poses)

    def peer_descriptors(self, peer: int) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
        """(ids in increasing order, their descriptor rows) held of `peer` (copies), or
        (None, None) if none."""
        with self.lock:
            pd = self._peer_desc.get(peer)
            return pd.stacked() if pd else (None, None)

    def set_peer_poses(self, peer: int, poses: dict[int, np.ndarray]) -> None:
        """Latest camera-to-world poses of peer keyframes (peer's frame), e.g. pose updates."""
        with self.lock:
            self._peer_pose.setdefault(peer, {}).update(
                {int(k): np.asarray(v, np.float64) for k, v in poses.items()}
            )

    def peer_joined(self, peer: int) -> list[tuple[int, object]]:
        with self.lock:
            self._live.add(peer)
            return [(peer, self._announcement())] if self.graph.edges else []

    def peer_left(self, peer: int) -> None:
        with self.lock:
            self._live.discard(peer)
            if self._open.pop(peer, None) is not None:
                self.counts.abandoned += 1
            for k in [k for k in self._served if k[0] == peer]:
                del self._served[k]

    # ------------------------------------------------------------------ queries
    def verified(self, peer: int) -> bool:
        """Does this agent hold an accepted (non-outlier) edge with `peer`?"""
        with self.lock:
            bad = set(self.solution.outliers)
            return any(
                {e.a, e.b} == {self.agent, peer} and k not in bad
                for k, e in self.graph.edges.items()
            )

    def settled(self, peer: int) -> bool:
        """The pair's registration is over for good: verified, nothing open with `peer`,
        and this agent will ask it for no more checks (enough_edges accepted, or the
        pair's max_checks spent, both directions), so no later edge comes from this side."""
        with self.lock:
            n_edges = sum(1 for e in self.graph.edges.values() if {e.a, e.b} == {self.agent, peer})
            spent = len(self._tried.get(peer, ())) + self._served_n.get(peer, 0)
            final = n_edges >= self.p.enough_edges or spent >= self.p.max_checks
            return peer not in self._open and final and self.verified(peer)

    def T_to_global(self) -> np.ndarray:
        with self.lock:
            return self.solution.T_to_global[self.agent].copy()

    # ------------------------------------------------------------------ clock
    def tick(self) -> list[tuple[int, object]]:
        """Retries, time-outs and new requests from the current candidates."""
        from protocol.messages import LoopRequest

        out: list[tuple[int, object]] = []
        with self.lock:
            if self._rederive():
                out += self._resolve()
            now = self.clock()
            for peer, o in list(self._open.items()):
                if now - o.sent_at < self.p.retry_s:
                    continue
                if o.tries >= self.p.max_tries:
                    del self._open[peer]
                    self.counts.timeouts += 1
                    continue
                o.tries += 1
                o.sent_at = now
                self.counts.request_retries += 1
                if o.result is not None:
                    out.append((peer, o.result))
                else:
                    out.append((peer, LoopRequest(o.request_id, o.my_kf, o.peer_kf, o.score)))
            for peer in sorted(self._live):
                if peer in self._open:
                    continue
                c = self._next_candidate(peer)
                if c is None:
                    continue
                self._next_id += 1
                self._tried.setdefault(peer, set()).add((c.my_kf, c.peer_kf))
                self._open[peer] = _Open(self._next_id, c.my_kf, c.peer_kf, c.score, now)
                self.counts.requests_sent += 1
                out.append((peer, LoopRequest(self._next_id, c.my_kf, c.peer_kf, c.score)))
        return out

    def _next_candidate(self, peer: int):
        tried = self._tried.get(peer, set())
        pd = self._peer_desc.get(peer) or PeerDescriptors()
        own = [k for k in self._own_ids if self._checkable(k)]
        earned = 1 + min(len(own), len(pd)) // max(self.p.kfs_per_check, 1)
        done = self.progress() if self.progress is not None else None
        if done is not None and done < 1.0:  # a sequence of known length, still running:
            # also spread evenly over it, so an overlap late in the sequence keeps its share
            # (earning by wall time had spent them all on the first keyframes of a slow run)
            earned = min(earned, 1 + int((self.p.max_checks - 1) * max(done, 0.0)))
        elif self.p.check_every_s > 0:  # and with time: a pair whose keyframes stopped
            # coming (the sequence is over, an agent at rest) is not stuck with spent checks
            earned += int((self.clock() - self.t0) / self.p.check_every_s)
        if len(tried) + self._served_n.get(peer, 0) >= min(self.p.max_checks, earned):
            self._idle("budget")
            return None  # the pair's checks, both directions, are spent (for now)
        n_edges = sum(1 for e in self.graph.edges.values() if {e.a, e.b} == {self.agent, peer})
        if n_edges >= self.p.enough_edges:
            self._idle("enough_edges")
            return None
        if not pd or not own:
            self._idle("no_keyframes")
            return None
        peer_ids, peer_rows = pd.stacked()
        pids = peer_ids.tolist()
        args = (
            np.array(own),
            np.stack([self._own_desc[k] for k in own]),
            peer_ids,
            peer_rows,
        )
        # tiers, most trusted first: mutual NN with temporal support, mutual NN alone,
        # each side's top 3, then every pair by relative score; the check budget
        # (max_checks) bounds how far down the list the geometry is asked
        base = vars(self.p.overlap)
        tiers = (
            self.p.overlap,
            OverlapParams(**{**base, "min_support": 1}),
            OverlapParams(**{**base, "min_support": 1, "rank": 3}),
            OverlapParams(**{**base, "min_support": 1, "rank": max(len(own), len(pids))}),
        )
        pos_own = {k: i for i, k in enumerate(own)}
        pos_peer = {k: i for i, k in enumerate(pids)}
        near = [(pos_own.get(a), pos_peer.get(b)) for a, b in tried]
        r = self.p.suppress_kf

        def fresh(c) -> bool:
            i, j = pos_own[c.my_kf], pos_peer[c.peer_kf]
            return all(a is None or b is None or abs(a - i) > r or abs(b - j) > r for a, b in near)

        for c in self._guided(peer, own, pids):
            if (c.my_kf, c.peer_kf) not in tried and fresh(c):
                return c
        for params in tiers:
            for c in find_candidates(*args, params):
                if (c.my_kf, c.peer_kf) not in tried and fresh(c):
                    return c
        self._idle("no_fresh_candidate")
        return None

    def _idle(self, reason: str) -> None:
        """Count why a tick asked for no check (frames.json counts: idle)."""
        self.counts.idle[reason] = self.counts.idle.get(reason, 0) + 1

    def _guided(self, peer: int, own: list[int], pids: list[int]) -> list:
        """Once the pair is registered, the keyframe poses predict where the views
        overlap: pairs whose cameras (moved into one frame) lie within guide_m with
        axes within guide_deg (less than the field of view, so the frusta share
        ground), best first by distance / guide_m + angle / guide_deg (in
        Candidate.rel, negated). Geometry still decides."""
        from mcnd.collab.overlap import Candidate

        if not self.verified(peer) or peer not in self.solution.T_to_global:
            return []
        X = self.solution.T_to_global
        T_me_peer = np.linalg.inv(X[self.agent]) @ X[peer]  # peer frame -> mine
        pp = self._peer_pose.get(peer, {})
        mine = [(k, P) for k in own if (P := self.pose_of(k)) is not None]
        out = []
        for j in pids:
            if j not in pp:
                continue
            Q = T_me_peer @ pp[j]
            for i, P in mine:
                d = float(np.linalg.norm(P[:3, 3] - Q[:3, 3]))
                ang = float(np.degrees(np.arccos(np.clip(P[:3, 2] @ Q[:3, 2], -1.0, 1.0))))
                if d <= self.p.guide_m and ang <= self.p.guide_deg:
                    score = d / self.p.guide_m + ang / self.p.guide_deg
                    out.append(Candidate(i, j, float(np.cos(np.radians(ang))), -score, 0))
        out.sort(key=lambda c: -c.rel)  # best first
        return out

    # ------------------------------------------------------------------ messages
    def on_message(self, peer: int, msg: object) -> list[tuple[int, object]]:
        """A decoded loop-channel message from `peer` -> the messages to send."""
        from protocol.messages import (
            AlignmentResult,
            CheckPacket,
            FrameAnnouncement,
            LoopAck,
            LoopRequest,
        )

        with self.lock:
            if isinstance(msg, LoopRequest):
                return self._on_request(peer, msg)
            if isinstance(msg, CheckPacket):
                return self._on_packet(peer, msg)
            if isinstance(msg, AlignmentResult):
                return self._on_result(peer, msg)
            if isinstance(msg, LoopAck):
                o = self._open.get(peer)
                if o is not None and o.request_id == msg.request_id and o.result is not None:
                    del self._open[peer]
                return []
            if isinstance(msg, FrameAnnouncement):
                return self._on_announcement(peer, msg)
        return []

    def _on_request(self, peer: int, msg) -> list[tuple[int, object]]:
        key = (peer, msg.request_id)
        if key in self._served:
            self.counts.packets_resent += 1
            return [(peer, self._served[key])]
        mine = self._open.get(peer)
        if mine is not None and mine.result is None and self.agent < peer:
            return []  # crossing requests: the lower id's goes first; the peer retries
        if mine is not None and mine.result is None:
            del self._open[peer]  # the higher id gives way; its candidate is tried later
            self._tried.get(peer, set()).discard((mine.my_kf, mine.peer_kf))
        feats = self._features(msg.target_kf)
        pose = self.pose_of(msg.target_kf) if feats is not None else None
        if feats is None or pose is None:
            return []
        pkt = to_packet(
            feats,
            request_id=msg.request_id,
            kf_id=msg.target_kf,
            intrinsics=self.intrinsics,
            pose=pose,
        )
        self._served[key] = pkt
        self._served_n[peer] = self._served_n.get(peer, 0) + 1
        self.counts.packets_served += 1
        return [(peer, pkt)]

    def _reject(self, reason: str) -> None:
        self.counts.rejected += 1
        self.counts.reject_reasons[reason] = self.counts.reject_reasons.get(reason, 0) + 1

    def _on_packet(self, peer: int, pkt) -> list[tuple[int, object]]:
        from protocol.messages import AlignmentResult

        o = self._open.get(peer)
        if o is None or o.request_id != pkt.request_id or o.peer_kf != pkt.kf_id:
            self.counts.unsolicited += 1
            return []
        if o.result is not None:
            return []  # a resent packet: the check is done, the result is on its way
        mine = self._features(o.my_kf)
        my_pose = self.pose_of(o.my_kf)
        if mine is None or my_pose is None:
            del self._open[peer]
            return []
        self.counts.checks += 1
        out = verify_pair(mine, from_packet(pkt), self.p.thresholds, self.rng)
        # agent frames: mine <- my camera <- their camera <- their frame
        T_mine_theirs = my_pose @ out.T_ab @ np.linalg.inv(np.asarray(pkt.pose, np.float64))
        self.log.append(
            {
                "peer": peer,
                "request_id": o.request_id,
                "my_kf": o.my_kf,
                "peer_kf": o.peer_kf,
                "score": round(o.score, 4),
                "matches": out.matches,
                "inliers": out.inliers,
                "rmse_m": round(out.rmse_m, 5),
                "icp_rmse_m": round(out.icp_rmse_m, 5),
                "icp_fitness": round(out.icp_fitness, 4),
                "accepted": out.accepted,
                "weak": out.weak,
                "reason": out.reason,
                "t_s": round(self.clock() - self.t0, 3),
            }
        )
        if out.accepted:
            self.counts.accepted += 1
            if self.counts.first_accept_s is None:
                self.counts.first_accept_s = round(self.clock() - self.t0, 3)
            e = InterAgentEdge(
                self.agent, o.my_kf, peer, o.peer_kf, T_mine_theirs, out.inliers, out.rmse_m
            )
            self.graph.add(e)
            self._set_cam(e, np.asarray(out.T_ab, np.float64))
        else:
            self._reject(out.reason)
        res = AlignmentResult(
            request_id=o.request_id,
            src_kf=o.my_kf,
            dst_kf=o.peer_kf,
            transform=np.linalg.inv(T_mine_theirs) if out.accepted else np.eye(4),
            matches=out.matches,
            inliers=out.inliers,
            rmse_m=out.rmse_m,
            icp_rmse_m=out.icp_rmse_m,
            icp_fitness=min(max(out.icp_fitness, 0.0), 1.0),
            accepted=out.accepted,
            reason=out.reason,
        )
        o.result, o.sent_at, o.tries = res, self.clock(), 1
        return [(peer, res)] + self._resolve()

    def _on_result(self, peer: int, res) -> list[tuple[int, object]]:
        from protocol.messages import LoopAck

        self.counts.results_received += 1
        key = (peer, res.request_id)
        ack = [(peer, LoopAck(request_id=res.request_id, kind="align_res"))]
        if key in self._results_seen:
            return ack
        served = self._served.get(key)
        if served is None or served.kf_id != res.dst_kf:
            self.counts.results_forged += 1  # a result for a packet this agent never sent
            return []
        self._results_seen.add(key)
        if not res.accepted:
            return ack
        self.counts.results_applied += 1
        # transform: their frame -> mine (T_dst_src with me the destination)
        T = np.asarray(res.transform, np.float64)
        e = InterAgentEdge(self.agent, res.dst_kf, peer, res.src_kf, T, res.inliers, res.rmse_m)
        self.graph.add(e)
        P_theirs = self._peer_pose.get(peer, {}).get(int(res.src_kf))
        if P_theirs is not None:  # my camera <- their camera, with the poses of the check
            self._set_cam(e, np.linalg.inv(np.asarray(served.pose, np.float64)) @ T @ P_theirs)
        return ack + self._resolve()

    def _on_announcement(self, peer: int, ann) -> list[tuple[int, object]]:
        # edges are merged whatever the version says (adding a known edge changes nothing,
        # and _resolve re-announces only on a change): an announcement that arrives out of
        # order or repeats a version must not hide an edge (it left a chain's far agent
        # outside the component)
        self._ann_seen[peer] = max(ann.version, self._ann_seen.get(peer, 0))
        self.counts.announcements_received += 1
        for (a, b), (ka, kb), T, n, r in zip(
            ann.edge_agents.tolist(),
            ann.edge_kfs.tolist(),
            ann.edge_T,
            ann.edge_inliers.tolist(),
            ann.edge_rmse.tolist(),
            strict=True,
        ):
            if self.agent in (a, b) and peer not in (a, b):
                continue  # an edge of mine only comes from the peer it links me to
            e = InterAgentEdge(a, ka, b, kb, np.asarray(T, np.float64), int(n), float(r))
            if e.key() in self._cam:
                continue  # mine, measured here: derived from the latest poses (_rederive)
            self.graph.add(e)
            if self.agent in (a, b):  # mine, its result lost: follow the poses from now on
                Pa, Pb = self._pose(a, ka), self._pose(b, kb)
                if Pa is not None and Pb is not None:
                    self._set_cam(e, np.linalg.inv(Pa) @ e.T_ab @ Pb)
        return self._resolve()

    # ------------------------------------------------------------------ frames
    def _resolve(self) -> list[tuple[int, object]]:
        """Re-solve the agent-frame graph; announce to every live peer if it changed."""
        for k in self.graph.edges:
            self._accepted_s.setdefault(k, round(self.clock() - self.t0, 3))
        self.solution = self.graph.solve(self.agent)
        for e in self.graph.edges.values():
            other = e.b if e.a == self.agent else e.a if e.b == self.agent else None
            if other is not None and other not in self.verified_s and self.verified(other):
                self.verified_s[other] = round(self.clock() - self.t0, 3)
        old = self._announced
        new = self.solution
        changed = (
            old is None
            or old.root != new.root
            or old.component != new.component
            or len(self.graph.edges) != getattr(self, "_announced_edges", -1)
            or np.abs(old.T_to_global[self.agent] - new.T_to_global[self.agent]).max()
            > self.p.announce_eps_m
        )
        if not changed or not self.graph.edges:
            return []
        self._announced = new
        self._announced_edges = len(self.graph.edges)
        self._ann_version += 1
        ann = self._announcement()
        self.counts.announcements_sent += len(self._live)
        return [(p, ann) for p in sorted(self._live)]

    def _announcement(self):
        from protocol.messages import FrameAnnouncement

        es = list(self.graph.edges.values())
        return FrameAnnouncement(
            version=max(self._ann_version, 1),
            root=self.solution.root,
            component=list(self.solution.component),
            transform=self.solution.T_to_global[self.agent],
            edge_agents=np.array([[e.a, e.b] for e in es], np.int64).reshape(-1, 2),
            edge_kfs=np.array([[e.kf_a, e.kf_b] for e in es], np.int64).reshape(-1, 2),
            edge_T=np.array([e.T_ab for e in es], np.float64).reshape(-1, 4, 4),
            edge_inliers=np.array([e.inliers for e in es], np.int64),
            edge_rmse=np.array([e.rmse_m for e in es], np.float32),
        )

    # ------------------------------------------------------------------ resume
    REQUEST_ID_SKIP = 1 << 16  # a resumed agent's request ids jump past any it may have sent

    def state_dict(self) -> dict:
        """What a restarted agent keeps: its keyframes (descriptors, the check features
        given or computed so far; features_of computes the others again), the
        agent-frame graph and its history. Peer keyframes and open checks are not kept:
        the peers re-send their keyframes and announcements when they see it join."""
        with self.lock:
            return {
                "own_ids": list(self._own_ids),
                "own_desc": dict(self._own_desc),
                "own_feats": dict(self._own_feats),
                "edges": list(self.graph.edges.values()),
                "counts": self.counts,
                "log": list(self.log),
                "verified_s": dict(self.verified_s),
                "accepted_s": dict(self._accepted_s),
                "ann_version": self._ann_version,
                "next_id": self._next_id,
                "cam": dict(self._cam),
                "cam_check": dict(self._cam_check),
                "refined": dict(self.refined),
            }

    def load_state_dict(self, s: dict) -> None:
        """Continue from state_dict(); request ids skip ahead, so none issued after the
        state was taken is reused (a peer takes a repeated id for a retry)."""
        with self.lock:
            self._own_ids = list(s["own_ids"])
            self._own_desc, self._own_feats = dict(s["own_desc"]), dict(s["own_feats"])
            self._given = set(self._own_feats)  # as given: kept (they may not be computable)
            self.graph.edges = {}
            for e in s["edges"]:
                self.graph.add(e)
            self.counts, self.log = s["counts"], list(s["log"])
            self.verified_s, self._accepted_s = dict(s["verified_s"]), dict(s["accepted_s"])
            self._ann_version = int(s["ann_version"])
            self._next_id = int(s["next_id"]) + self.REQUEST_ID_SKIP
            self._cam, self._cam_check = dict(s.get("cam", {})), dict(s.get("cam_check", {}))
            self.refined = dict(s.get("refined", {}))
            self.solution = self.graph.solve(self.agent)

    # ------------------------------------------------------------------ camera-level edges
    def _pose(self, agent: int, kf: int) -> np.ndarray | None:
        """Latest known pose of a keyframe of this agent or of a peer (its own frame)."""
        if agent == self.agent:
            P = self.pose_of(kf)
        else:
            P = self._peer_pose.get(agent, {}).get(kf)
        return None if P is None else np.asarray(P, np.float64)

    def _set_cam(self, e: InterAgentEdge, T_cam: np.ndarray) -> None:
        """Remember an own edge's camera-level measurement: T_cam (4, 4) maps e.b's camera
        (keyframe e.kf_b) into e.a's camera (keyframe e.kf_a)."""
        k = e.key()
        T = T_cam if e.a < e.b else np.linalg.inv(T_cam)  # stored oriented, a < b
        self._cam[k] = np.asarray(T, np.float64).copy()
        self._cam_check.setdefault(k, self._cam[k].copy())

    def _derive(self, k: tuple[int, int, int, int], T_cam: np.ndarray) -> np.ndarray | None:
        """T_ab (a < b) of edge k from a camera-level T_cam and the latest poses of both
        keyframes: P_a T_cam P_b^-1; None while a pose is unknown."""
        e = self.graph.edges[k]
        Pa, Pb = self._pose(e.a, e.kf_a), self._pose(e.b, e.kf_b)
        if Pa is None or Pb is None:
            return None
        return Pa @ T_cam @ np.linalg.inv(Pb)

    def _rederive(self, eps: float = 1e-6) -> bool:
        """Keyframe poses move after optimisation (own BA, the peer's pose updates): move
        every own edge's T_ab with them. True if an edge changed by more than eps."""
        import dataclasses

        changed = False
        for k, T_cam in self._cam.items():
            e = self.graph.edges.get(k)
            T = self._derive(k, T_cam) if e is not None else None
            if T is None or np.abs(T - e.T_ab).max() <= eps:
                continue
            self.graph.edges[k] = dataclasses.replace(e, T_ab=T)
            changed = True
        return changed

    # ------------------------------------------------------------------ refinement
    def refine_todo(
        self, peer: int, max_tries: int = 1
    ) -> list[tuple[tuple[int, int, int, int], int, np.ndarray]]:
        """Own edges with `peer` whose refinement was not accepted in fewer than max_tries
        tries: (key, own keyframe id, T (4, 4) peer's frame -> own frame), for the
        consistency-loss refinement (consistency.py)."""
        with self.lock:
            bad = set(self.solution.outliers)
            out = []
            for k, e in sorted(self.graph.edges.items()):
                if k in bad or {e.a, e.b} != {self.agent, peer}:
                    continue
                r = self.refined.get(k)
                if r is not None and (r["refined"] or r["attempts"] >= max_tries):
                    continue
                if e.a == self.agent:
                    out.append((k, e.kf_a, e.T_ab.copy()))
                else:
                    out.append((k, e.kf_b, np.linalg.inv(e.T_ab)))
            return out

    def set_refinement(self, k, res) -> list[tuple[int, object]]:
        """The outcome of refining edge k (a RefineResult, its T peer -> own): recorded for
        frames.json; if accepted, the edge takes the refined T (and its camera-level
        measurement follows), the frames are re-solved and announced."""
        with self.lock:
            e = self.graph.edges.get(k)
            tries = self.refined.get(k, {}).get("attempts", 0) + 1
            self.refined[k] = {**res.to_json(), "attempts": tries}
            if e is None or not res.accepted:
                return []
            T = np.asarray(res.T_ab, np.float64)
            T_ab = T if e.a == self.agent else np.linalg.inv(T)
            import dataclasses

            self.graph.edges[k] = dataclasses.replace(e, T_ab=T_ab)
            Pa, Pb = self._pose(e.a, e.kf_a), self._pose(e.b, e.kf_b)
            if k in self._cam and Pa is not None and Pb is not None:
                self._cam[k] = np.linalg.inv(Pa) @ T_ab @ Pb
            return self._resolve()

    # ------------------------------------------------------------------ reports
    def frames_doc(self) -> dict:
        """frames.json: T own -> global, component, every edge with its support."""
        with self.lock:
            sol = self.solution
            bad = set(sol.outliers)
            return {
                "agent": self.agent,
                "root": sol.root,
                "component": list(sol.component),
                "registered": len(sol.component) > 1,
                "T_to_global": np.round(sol.T_to_global[self.agent], 8).tolist(),
                "T_to_global_all": {
                    str(k): np.round(v, 8).tolist() for k, v in sol.T_to_global.items()
                },
                "edges": [
                    {
                        "a": e.a,
                        "kf_a": e.kf_a,
                        "b": e.b,
                        "kf_b": e.kf_b,
                        "T_ab": np.round(e.T_ab, 8).tolist(),
                        "inliers": e.inliers,
                        "rmse_m": e.rmse_m,
                        "outlier": k in bad,
                        "t_s": self._accepted_s.get(k),
                        **self._edge_extra(k),
                    }
                    for k, e in sorted(self.graph.edges.items())
                ],
                "checks": list(self.log),
                "counts": self.counts_doc(),
            }

    def _edge_extra(self, k) -> dict:
        """frames.json extras of an edge: the camera-level measurement, T_ab_check (the
        checked measurement moved by the latest poses, i.e. T_ab without the
        refinement) and the refinement's outcome."""
        out: dict = {"refined": bool(self.refined.get(k, {}).get("refined", False))}
        if k in self._cam:
            out["T_cam"] = np.round(self._cam[k], 8).tolist()
            T = self._derive(k, self._cam_check[k])
            if T is not None:
                out["T_ab_check"] = np.round(T, 8).tolist()
        if k in self.refined:
            out["refinement"] = dict(self.refined[k])
        return out

    def counts_doc(self) -> dict:
        with self.lock:
            d = dict(vars(self.counts))
            d["reject_reasons"] = dict(self.counts.reject_reasons)
            d["idle"] = dict(self.counts.idle)
            # registrations this agent has open now, and of those the ones whose result
            # waits for its acknowledgement (both 0: every exchange started has ended)
            d["open"] = len(self._open)
            d["unacked"] = sum(o.result is not None for o in self._open.values())
            ends = {e.b if e.a == self.agent else e.a for e in self.graph.edges.values()}
            d["verified_peers"] = sorted(p for p in ends - {self.agent} if self.verified(p))
            d["verified_s"] = {str(k): v for k, v in sorted(self.verified_s.items())}
            return d
