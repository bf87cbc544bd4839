"""The agent daemon: one agent, one process, the SLAM pipeline wired to the swarm.

Threads:

- SLAM: runs the single-agent pipeline frame by frame; for every new
  keyframe computes its global descriptor and queues it, with the keyframe
  pose, to every live peer; after optimisation moved keyframe poses, queues
  pose updates (at most every `pose_period_s`); keeps a snapshot of the
  field weights (version, arrays) for the weight server.
- net: the only consumer of the inbox that zenoh callbacks fill (they only
  enqueue): peer joins and leaves, received messages (decoded here, bad
  ones counted and dropped), weight queries (answered with a delta since the
  version the asking peer holds, one DeltaEncoder per peer).
- weights-<peer>: one per live peer; asks that peer for its weights since
  the version held and applies the answer, every `weights_period_s` while
  the two fields disagree, less often once they agree (PullSchedule of
  mcnd.collab.fusion). The answer to a query is sent at a finer change
  threshold for the rows that carry the overlap with that peer
  (Fusion.focus) until SLAM is over.
- report: rewrites links.json, peers/agent<K>.json, frames.json and
  status.json in the run folder every `report_period_s` and publishes link
  stats on the stats key every `stats_period_s`.
- loop: every `loop_period_s` asks the LoopManager (mcnd/collab/loops.py)
  for new check requests, retries and time-outs and sends them; the loop
  messages it receives are handed to the same manager by the net thread.

Own frames: the sequence is read through `WithoutGroundTruth`, so no GT
pose ever reaches the pipeline: the tracker starts at identity (this
agent's first camera is its frame's origin). Inter-agent loop closure puts
agents into one global frame (the lowest agent id of the component of
verified overlaps); weights flow only between verified pairs. At the end
`global_traj.txt` (every frame, global frame) and `frames.json` are
written.

At the end of the sequence the daemon tells its peers what is final (SlamOver,
mcnd.collab.endgame), writes the pipeline's outputs and keeps serving for
`linger_s` (less once it and every live peer hold each other's final state;
longer, up to `linger_wait_s` more, while a live registered peer's SLAM is not over,
its final state has not arrived, or it lacks this agent's: whichever agent finishes
first or last, both end holding each other's final field), then exits 0. SIGINT/SIGTERM stop the SLAM
loop between frames, flush everything and exit 0; a step (or the pipeline's
output writing) still running `stop_grace_s` after the signal is abandoned:
the network reports are flushed, the pipeline's outputs are not. Nothing here fakes SLAM:
poses, keyframes and weights are the pipeline's.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mcnd.agent.checkpoint import (
    ResumeWriter,
    load_resume,
    restoring,
    save_json_atomic,
    save_npz_atomic,
)
from mcnd.agent.memprobe import MemoryProbe
from mcnd.collab.endgame import EndGame
from mcnd.data.frames import usable_frames
from mcnd.fileio import make_dirs
from mcnd.net.inbox import Inbox, MiB
from mcnd.net.links import Links, write_json_atomic
from mcnd.net.peers import PeerEvent, Peers
from mcnd.net.transport import Message as WireMessage
from mcnd.net.transport import Request, Transport

log = logging.getLogger("mcnd.daemon")

POSE_EPS = 1e-6  # translation (m) / rotation-matrix entry change that counts as "moved"


class WithoutGroundTruth:
    """A sequence whose frames carry no GT pose (pose=None): what a daemon reads."""

    def __init__(self, sequence: Any):
        self._seq = sequence
        self.intrinsics = sequence.intrinsics
        self.path = getattr(sequence, "path", None)

    def __len__(self) -> int:
        return len(self._seq)

    @property
    def has_gt_poses(self) -> bool:
        return False

    def frame(self, i: int) -> Any:
        return dataclasses.replace(self._seq.frame(i), pose=None)


@dataclass
class PeerRecord:
    """What this agent received from one peer."""

    agent: int
    live: bool = False
    joins: int = 0
    leaves: int = 0
    hello: dict | None = None
    hello_since_join: bool = False  # a hello came after the latest join
    restarts: int = 0  # new processes recognised by their hello alone (no leave seen)
    msgs: dict[str, int] = field(default_factory=dict)
    bad_msgs: int = 0
    bad_reasons: list[str] = field(default_factory=list)
    desc_bytes: int = 0  # of one descriptor
    # the descriptors when no loop manager takes them (mcnd.collab.loops.PeerDescriptors;
    # else the loop manager holds them, once)
    kf_desc: Any = None
    kf_poses: dict[int, np.ndarray] = field(default_factory=dict)
    kf_frames: dict[int, tuple[int, float]] = field(default_factory=dict)
    desc_method: str = ""
    pose_version: int = 0
    # pose_version when the peer last left (pose_version itself restarts at 0 then): what
    # of its poses this agent held at the leave, e.g. its final ones at the endgame's end
    pose_version_at_leave: int = 0
    weights: Any = None  # protocol.deltas.WeightsState
    weights_updates: int = 0
    weights_failures: int = 0
    weights_bytes: int = 0
    last_weights_s: float | None = None
    first_weights_s: float | None = None
    weights_replies: list[list] = field(default_factory=list)  # [t_s, type, bytes, version]
    pull_now: threading.Event = field(default_factory=threading.Event)  # wakes its puller

    def bad(self, reason: str) -> None:
        self.bad_msgs += 1
        if len(self.bad_reasons) < 20:
            self.bad_reasons.append(reason[:200])

    def to_json(self) -> dict:
        w = self.weights
        return {
            "agent": self.agent,
            "live": self.live,
            "joins": self.joins,
            "leaves": self.leaves,
            "hello": self.hello,
            "restarts": self.restarts,
            "msgs": dict(self.msgs),
            "bad_msgs": self.bad_msgs,
            "bad_reasons": list(self.bad_reasons),
            "keyframes": len(self.kf_frames),
            "descriptor_method": self.desc_method,
            "descriptor_bytes": self.desc_bytes,
            "pose_version": self.pose_version,
            "pose_version_at_leave": self.pose_version_at_leave,
            "kf_poses": {str(k): np.asarray(v).round(6).tolist() for k, v in self.kf_poses.items()},
            "kf_frames": {str(k): list(v) for k, v in self.kf_frames.items()},
            "weights_version": int(w.version) if w is not None else 0,
            "weights_tensors": len(w.tensors) if w is not None else 0,
            "weights_updates": self.weights_updates,
            "weights_failures": self.weights_failures,
            "weights_bytes": self.weights_bytes,
            "last_weights_s": self.last_weights_s,
            "first_weights_s": self.first_weights_s,
            "weights_replies": [list(r) for r in self.weights_replies],
        }


@dataclass
class Progress:
    state: str = "starting"  # starting, waiting, running, lingering, stopping, done, failed
    frame: int = 0
    n_frames: int = 0
    keyframes: int = 0
    pose_update_batches: int = 0
    map_version: int = 0
    error: str = ""


class Daemon:
    """One agent: pipeline + metered links + peers. Build with `run_agent` from a Config."""

    def __init__(
        self,
        *,
        agent: int,
        swarm: str,
        transport: Transport,
        links: Links,
        pipeline: Any,
        sequence: Any,
        describe: Callable[[np.ndarray], np.ndarray],
        descriptor_method: str,
        delta_encoder: Callable[[], Any],
        run_dir: Path,
        preset: str = "",
        linger_s: float = 5.0,
        linger_wait_s: float = 0.0,
        weights_period_s: float = 3.0,
        pose_period_s: float = 1.0,
        report_period_s: float = 2.0,
        stats_period_s: float = 2.0,
        query_timeout_s: float = 60.0,
        wait_peers: int = 0,
        wait_peers_s: float = 30.0,
        stop_grace_s: float = 30.0,
        fps: float = 0.0,
        loops: Any = None,
        check_features: Callable[[Any], Any] | None = None,
        loop_period_s: float = 0.2,
        fusion: Any = None,
        refine_rays: int = 0,
        stage_two: Any = None,
        inbox_peer_mb: float = 64.0,
        inbox_total_mb: float = 256.0,
        refine_at: str = "end",
        global_mesh_voxel_m: float = 0.0,
        global_mesh_keep_m: float = 0.05,
        global_mesh_peer_views: int = 80,
        global_mesh_peer_step: int = 1,
        global_mesh_carve_m: float = 0.0,
        view: Any = None,
        resume_every_s: float = 0.0,
        resume_max_share: float = 0.0,
        pull_schedule: Callable[[], Any] | None = None,
        weights_budget: Callable[[], Any] | None = None,
    ):
        from mcnd.collab.fusion import WeightsBudget
        from protocol import keys

        self.keys = keys
        self.agent, self.swarm = agent, swarm
        self.transport, self.links = transport, links
        self.pipeline, self.sequence = pipeline, sequence
        self.describe, self.descriptor_method = describe, descriptor_method
        self.new_encoder = delta_encoder
        self.new_budget = weights_budget or WeightsBudget  # () -> one peer's weights budget
        self.run_dir = Path(run_dir)
        self.preset = preset
        self.linger_s = linger_s
        self.linger_wait_s = linger_wait_s  # past linger_s, while a peer's final state is due
        self.weights_period_s = weights_period_s
        self.pose_period_s = pose_period_s
        self.report_period_s = report_period_s
        self.stats_period_s = stats_period_s
        self.query_timeout_s = query_timeout_s
        self.wait_peers, self.wait_peers_s = wait_peers, wait_peers_s
        self.stop_grace_s = stop_grace_s
        self.fps = fps
        self.loops = loops  # mcnd.collab.loops.LoopManager (None: no inter-agent loops)
        self.check_features = check_features  # frame -> KeyframeFeatures
        self.loop_period_s = loop_period_s
        self.fusion = fusion  # mcnd.collab.fusion.Fusion (None: no distillation)
        self.pull_schedule = pull_schedule  # () -> PullSchedule (None: every weights_period_s)
        self._focus: dict[int, dict[str, np.ndarray]] = {}  # peer -> own rows of the overlap
        self._slam_over = False  # the final map: no focus any more, every row at one threshold
        self.endgame = EndGame()  # when the linger may end (mcnd.collab.endgame)
        self._final: tuple[int, int] | None = None  # final (weights, pose) versions once over
        self._wrap_lock = threading.Lock()  # _wrap_up; taken before self.lock, never under it
        self.refine_rays = refine_rays  # consistency-loss refinement of edges (0: off)
        self.stage_two = stage_two  # StageTwoParams: bend global_traj.txt (None: rigid move)
        self.stage_two_result: Any = None  # its StageTwoResult, for frames.json
        self.refine_at = refine_at  # "end": at the final round; "weights": once they arrive
        self._slam_started: float | None = None
        self._slam_ended: float | None = None  # the last frame's step done (monotonic)
        self.view = view  # mcnd.viz.rerun_view.LiveView (None: no live view)
        self._viewed_edges: set = set()
        self._view_prev: dict[int, tuple[float, dict[str, int]]] = {}
        self.global_mesh_voxel_m = global_mesh_voxel_m  # 0: no global_mesh.ply
        self.global_mesh_keep_m = global_mesh_keep_m  # floaters: off every observed surface
        self.global_mesh_peer_views = global_mesh_peer_views  # a peer's keyframes rendered
        self.global_mesh_peer_step = global_mesh_peer_step  # on every n-th store-grid pixel
        self.global_mesh_carve_m = global_mesh_carve_m  # peers' surface own depth saw past
        self.queries_refused = 0
        self.resume_dir = self.run_dir / "resume"
        self.resume = ResumeWriter(
            self.resume_dir / "state.pt", resume_every_s, agent, len(sequence), resume_max_share
        )
        self._start_frame = 0  # frames before it were done before a restart (--resume)
        self._issued_weights = 0  # highest weights version offered to peers

        self.t0 = time.monotonic()
        self.started_unix = time.time()
        self.inbox = Inbox(int(inbox_peer_mb * MiB), int(inbox_total_mb * MiB))
        self.stop = threading.Event()  # SIGINT/SIGTERM: stop SLAM, flush, exit
        self.finished = threading.Event()  # everything winds down
        self.lock = threading.RLock()
        self.progress = Progress(n_frames=len(sequence))
        self.records: dict[int, PeerRecord] = {}
        self.encoders: dict[int, Any] = {}
        self.budgets: dict[int, Any] = {}  # peer -> WeightsBudget of what it is sent
        self._seq: dict[tuple[int, str], int] = {}
        # our keyframes: id -> (frame index, timestamp, descriptor); poses as last sent
        self.my_kfs: dict[int, tuple[int, float, np.ndarray]] = {}
        self.sent_poses: dict[int, np.ndarray] = {}
        # a leaf lock for sent_poses (written under self.lock too): own_pose is called by
        # the LoopManager under its own lock, and this daemon calls the LoopManager while
        # holding self.lock (status_doc, _on_message), so own_pose must not take self.lock
        self._pose_lock = threading.Lock()
        self.pose_version = 0
        self._last_pose_send = 0.0
        self.snapshot: tuple[int, dict[str, np.ndarray]] | None = None
        self.bad_unknown = 0
        self.queries_answered = 0
        self.queries_empty = 0
        self.queries_held = 0  # weights replies held back by the budget or a still overlap
        self._final_held: set[int] = set()  # peers told their final field does not fit
        self._trimmed: tuple[float, float] | None = None  # (monotonic s, RSS MB) of _trim_heap
        # memory.jsonl by attribute every N frames with MCND_MEMORY_EVERY=N (a diagnostic)
        self.memprobe = MemoryProbe.from_env(self.run_dir, os.environ)
        self._handles: list[Any] = []
        self._pullers: dict[int, threading.Thread] = {}
        self.peers: Peers | None = None

    # ------------------------------------------------------------------ util
    def record(self, agent: int) -> PeerRecord:
        with self.lock:
            r = self.records.get(agent)
            if r is None:
                r = self.records[agent] = PeerRecord(agent)
            return r

    def _next_seq(self, peer: int, channel: str) -> int:
        with self.lock:
            n = self._seq.get((peer, channel), 0) + 1
            self._seq[(peer, channel)] = n
            return n

    def _send(self, peer: int, msg: Any) -> None:
        from protocol import encode

        channel = str(msg.CHANNEL)
        payload = encode(msg, src=self.agent, seq=self._next_seq(peer, channel))
        key = self.keys.link_key(self.swarm, self.agent, peer, channel)
        self.links.get(peer).send(channel, key, payload)

    def live_peers(self) -> list[int]:
        return self.peers.live() if self.peers is not None else []

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def pair_verified(self, peer: int) -> bool:
        """Weights flow on a pair once it has a verified overlap (always without loops)."""
        return self.loops is None or self.loops.verified(peer)

    def _send_all(self, out: list[tuple[int, Any]]) -> None:
        live = set(self.live_peers())
        for peer, msg in out:
            if peer in live:
                self._send(peer, msg)

    def own_pose(self, kf_id: int) -> np.ndarray | None:
        """The keyframe's pose as last sent to the peers (own frame); takes only the leaf
        lock (the LoopManager calls it holding its own lock)."""
        with self._pose_lock:
            T = self.sent_poses.get(kf_id)
            return None if T is None else T.copy()

    def own_check_features(self, kf_id: int) -> Any:
        """Check features of an own keyframe, from its frame read again from the sequence
        (the LoopManager asks for the few it checks); None if unknown or unreadable.
        Called under the LoopManager's lock: no self.lock (my_kfs.get is one atomic read)."""
        entry = self.my_kfs.get(kf_id)
        if entry is None or self.check_features is None:
            return None
        try:
            return self.check_features(self.sequence.frame(entry[0]))
        except Exception:
            log.exception("agent %d: check features of keyframe %d", self.agent, kf_id)
            return None

    def _loop_loop(self) -> None:
        if self.loops is None:
            return
        while not self.finished.wait(self.loop_period_s):
            try:
                self._send_all(self.loops.tick())
            except Exception:
                log.exception("agent %d: loop", self.agent)

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        """Run to the end (or a stop signal); the process exit code."""
        make_dirs(self.run_dir / "peers")
        k = self.keys
        self._handles.append(
            self.transport.subscribe(k.inbox_pattern(self.swarm, self.agent), self._on_sample)
        )
        self._handles.append(
            self.transport.serve(k.weights_key(self.swarm, self.agent), self._on_query)
        )
        self.peers = Peers(self.transport, self.swarm, self.agent, self.inbox)
        threads = [
            threading.Thread(target=self._net_loop, name="net", daemon=True),
            threading.Thread(target=self._report_loop, name="report", daemon=True),
            threading.Thread(target=self._loop_loop, name="loop", daemon=True),
        ]
        for t in threads:
            t.start()
        slam = threading.Thread(target=self._slam, name="slam", daemon=True)
        slam.start()
        stop_deadline = None
        while slam.is_alive():
            slam.join(timeout=0.2)
            if self.stop.is_set() and stop_deadline is None:
                stop_deadline = time.monotonic() + self.stop_grace_s
            if stop_deadline is not None and time.monotonic() > stop_deadline:
                log.warning(
                    "agent %d: the pipeline did not stop within %.0f s of the signal;"
                    " exiting without its outputs",
                    self.agent,
                    self.stop_grace_s,
                )
                with self.lock:
                    self.progress.error = (
                        "stopped by a signal before the pipeline wrote its outputs"
                    )
                    self.progress.state = "failed"  # outputs are missing: not a clean exit
                break
        failed = self.progress.state == "failed"
        if not failed and not self.stop.is_set():
            self._set_state("lingering")
            log.info("agent %d: sequence done, serving for %.1f s", self.agent, self.linger_s)
            self._linger()
        # from here on what a peer's leaving abandons was in flight at this agent's stop
        # (counted apart), also while the diagnostic sample below walks (1-3 s: a soak's
        # link 2->1 abandoned 115 bytes there, a peer leaving during agent 2's walk)
        self.links.stopping()
        if self.memprobe is not None:  # what is held at the end, peers' final state in
            self._memory_sample(final=True, stage="linger")
        self._set_state("stopping")
        self.finished.set()
        with self.lock:
            for r in self.records.values():
                r.pull_now.set()
        self.inbox.put(None)
        for l in self.links.all():
            l.flush(1.0)
        self.peers.close()
        for h in self._handles:
            h.close()
        for t in threads:
            t.join(timeout=2.0)
        if not failed:
            try:  # SLAM is over: a last round with what the peers sent, then the global map
                if self._fuse(final=True):
                    self.pipeline.write_checkpoint(self.run_dir / "checkpoint")
                if self.fusion is not None:  # the last round is done: its Adam moments go
                    self.fusion.drop_optimizer()
                self.write_global_mesh()
            except Exception:
                log.exception("agent %d: final fusion / global_mesh.ply failed", self.agent)
            if self.memprobe is not None:  # and after the last round (peers' chains built)
                self._memory_sample(final=True, stage="end")
        self._set_state("failed" if failed else "done")
        self.write_reports(final=True)
        if self.view is not None:
            frames = self._peer_frames()
            traj = self.pipeline.pose_source.trajectory()
            if len(frames) > 1 and self.agent in frames and len(traj):
                # the whole path in the global frame (registration may come after SLAM)
                self.view.path(len(traj), frames[self.agent][None] @ traj, "global")
            try:
                self._view_network()
            except Exception:
                log.exception("agent %d: live view", self.agent)
            self.view.close()
        self.links.close()
        return 1 if failed else 0

    def _linger(self) -> None:
        """Serve peers for linger_s after the sequence, or until the peers live when it
        began have all left with both sides done (nobody is left to serve: the last agent
        of a swarm does not wait for nothing; a peer that left before the end of the
        exchange, e.g. killed, may come back with --resume, so that one gets linger_s),
        or until this agent and every live peer hold each other's
        final state (mcnd.collab.endgame). With no peer live at its start it waits the
        whole linger_s (a peer may still come, or come back), unless every peer it knew
        left with both sides done. Past linger_s it goes on, up to linger_wait_s more, while
        a live peer it is registered with (a verified pair: weights travel) has not ended
        the exchange (_awaiting_final): a peer still in its sequence, one whose final
        weights are on their way, or one that has not got this agent's final field yet."""
        deadline = time.monotonic() + self.linger_s
        wait_end = deadline + self.linger_wait_s
        told = waited_for_restart = False
        served = bool(self.live_peers())
        if not served and self.endgame.all_parted(self._known_peers()):
            log.info("agent %d: every peer left with the final state; no linger", self.agent)
            return
        while True:
            rem = deadline - time.monotonic()
            if self.stop.wait(0.2 if rem <= 0 else min(0.2, rem)):
                return
            now = time.monotonic()
            if now >= deadline:
                waiting = self._awaiting_final() if now < wait_end else []
                if not waiting:
                    if told:
                        log.info("agent %d: the linger ends (%s)", self.agent,
                                 "waited its most" if now >= wait_end
                                 else "no registered live peer owes or lacks a final state")  # fmt: skip
                    return
                if not told:
                    log.info("agent %d: linger_s over; waiting up to %.0f s more for the final"
                             " state of registered peer(s) %s", self.agent, self.linger_wait_s,
                             waiting)  # fmt: skip
                    told = True
            if served and not self.live_peers():
                if self.endgame.all_parted(self._known_peers()):
                    log.info("agent %d: every peer has left; the linger ends", self.agent)
                    return
                if not waited_for_restart:  # one that crashed may come back (--resume)
                    log.info("agent %d: peer(s) left before the end of the exchange; serving"
                             " the linger out for a restart", self.agent)  # fmt: skip
                    waited_for_restart = True
            if self._wrap_up():
                log.info("agent %d: every peer and this agent hold the final state; the"
                         " linger ends", self.agent)  # fmt: skip
                return

    def _known_peers(self) -> list[int]:
        """Peers that ever joined."""
        with self.lock:
            return [a for a, r in self.records.items() if r.joins > 0]

    def _awaiting_final(self) -> list[int]:
        """Live peers this agent is registered with (a verified pair) that have not ended
        the exchange: their final state is not held here yet (no SlamOver from them, or
        not their final weights and poses), or they have not said `done` (they lack this
        agent's final field: an agent that finishes last serves it before it leaves)."""
        if self.loops is None:
            return []

        def settled(p: int) -> bool:  # both sides hold each other's final state
            f = self.endgame.final_of(p)
            return f is not None and f.done and self._done_with(p)

        return [p for p in self.live_peers() if self.pair_verified(p) and not settled(p)]

    def _done_with(self, peer: int) -> bool:
        """This agent holds the peer's final weights and poses, and their registration is
        settled (mcnd.collab.endgame)."""
        rec = self.record(peer)
        with self.lock:
            held_w = int(rec.weights.version) if rec.weights is not None else 0
            held_p = rec.pose_version
        settled = self.loops.settled(peer) if self.loops is not None else True
        return self.endgame.done_with(peer, held_w, held_p, settled)

    def _wrap_up(self) -> bool:
        """Once SLAM is over: a SlamOver to each live peer not yet told, or whose `done`
        changed. True when every live peer and this agent are done with each other."""
        with self.lock:
            final = self._final
        if final is None:
            return False
        from protocol.messages import SlamOver

        with self._wrap_lock:  # one at a time: a stale `done` is never sent after a newer one
            live = self.live_peers()
            for peer in live:
                done = self._done_with(peer)
                if self.endgame.should_send(peer, done):
                    msg = SlamOver(weights_version=final[0], pose_version=final[1], done=done)
                    self._send(peer, msg)
            return self.endgame.all_done(live, self._done_with)

    def _set_state(self, state: str) -> None:
        with self.lock:
            self.progress.state = state
        self.write_status()

    # ------------------------------------------------------------------ SLAM
    def _slam(self) -> None:
        try:
            if self.wait_peers > 0:
                self._set_state("waiting")
                deadline = time.monotonic() + self.wait_peers_s
                while (
                    len(self.live_peers()) < self.wait_peers
                    and time.monotonic() < deadline
                    and not self.stop.is_set()
                ):
                    time.sleep(0.05)
            self._set_state("running")
            t_start = time.monotonic()
            with self.lock:
                self._slam_started = t_start
            # a bad frame (unreadable, no valid depth, blank colour) is one warning, skipped
            warn = lambda line: log.warning("agent %d: %s", self.agent, line)
            start = done = self._start_frame
            for i, frame in usable_frames(self.sequence, warn, start=start):
                # a live camera delivers frame i at i / fps; SLAM slower than that just lags
                due = t_start + (i - start) / self.fps if self.fps > 0 else 0.0
                if self.fps > 0 and self.stop.wait(due - time.monotonic()):
                    break
                if self.stop.is_set():
                    break
                res = self.pipeline.step(frame)
                with self.lock:
                    self.progress.frame = i + 1
                if res.keyframe_id is not None:
                    self._on_keyframe(frame, res.keyframe_id)
                if res.map_iters:
                    self._fuse()
                if self.view is not None:
                    self._view_step(frame, res)
                self._send_pose_updates(force=False)
                done = i + 1
                self._save_resume_state(done, force=False)
                if self.memprobe is not None and self.memprobe.due(done):
                    self._memory_sample()  # between two frames: none of a step's temporaries
            with self.lock:
                self._slam_ended = time.monotonic()
            self._save_resume_state(done, force=True)  # a stop or a crash from here on resumes here
            # mapping.final_iters over all own keyframes, once the sequence is done (a stop
            # writes what it has at once, as `mcnd run` does after an interrupt)
            ref = None if self.stop.is_set() else self.pipeline.final_refine()
            if ref is not None:
                log.info(
                    "agent %d: final refinement, %d iterations: %.1f CPU s",
                    self.agent,
                    ref.iters,
                    ref.cpu_seconds,
                )
            self.pipeline.end_mapping()  # no frame is mapped from here: its Adam moments go
            self._send_pose_updates(force=True)
            with self.lock:
                focused, self._slam_over = bool(self._focus), True
            if focused:  # what waited off the overlap goes now: a version to carry it
                self.pipeline.mark_field_changed()
            self._take_snapshot()
            with self.lock:
                snap = self.snapshot
                self._final = (snap[0] if snap is not None else 0, self.pose_version)
            self._wrap_up()  # tell the peers what is final (SlamOver)
            self.pipeline.write_outputs(self.run_dir)
        except Exception as e:
            log.exception("agent %d: SLAM failed", self.agent)
            with self.lock:
                self.progress.state = "failed"
                self.progress.error = f"{type(e).__name__}: {e}"
            try:
                self.pipeline.write_outputs(self.run_dir)
            except Exception:
                log.exception("agent %d: writing outputs after the failure failed", self.agent)

    def _on_keyframe(self, frame: Any, kf_id: int) -> None:
        desc = np.asarray(self.describe(frame.rgb))
        pose = np.asarray(self.pipeline.keyframe_poses()[kf_id], dtype=np.float64)
        with self.lock:
            self.my_kfs[kf_id] = (int(frame.index), float(frame.timestamp), desc)
            with self._pose_lock:
                self.sent_poses[kf_id] = pose.copy()
            self.progress.keyframes = len(self.my_kfs)
        if self.loops is not None and self.check_features is not None:
            self.loops.add_own_keyframe(kf_id, desc)  # features: own_check_features, if checked
        msg = self._kf_batch([kf_id])
        for peer in self.live_peers():
            self._send(peer, msg)
        self._take_snapshot()

    def _kf_batch(self, ids: list[int]) -> Any:
        from protocol.messages import KeyframeDescriptors

        with self.lock:
            rows = [(k, *self.my_kfs[k]) for k in ids]
            poses = np.stack([self.sent_poses[k] for k in ids])
        return KeyframeDescriptors(
            kf_ids=np.array([r[0] for r in rows], dtype=np.int64),
            frame_indices=np.array([r[1] for r in rows], dtype=np.int64),
            timestamps=np.array([r[2] for r in rows], dtype=np.float64),
            descriptors=np.stack([r[3] for r in rows]),
            poses=poses,
            method=self.descriptor_method,
        )

    def _send_pose_updates(self, force: bool) -> None:
        """Queue the keyframe poses that optimisation moved since they were last sent."""
        from protocol.messages import PoseUpdates

        now = time.monotonic()
        if not force and now - self._last_pose_send < self.pose_period_s:
            return
        current = self.pipeline.keyframe_poses()
        with self.lock:
            moved = [
                k
                for k, T in current.items()
                if k in self.sent_poses
                and np.max(np.abs(np.asarray(T) - self.sent_poses[k])) > POSE_EPS
            ]
            if not moved:
                return
            with self._pose_lock:
                for k in moved:  # in place: no new small array a keyframe at every update
                    # (made among a frame's temporaries, a long-lived one pins their pages)
                    self.sent_poses[k][...] = current[k]
            self.pose_version += 1
            self.progress.pose_update_batches += 1
            msg = PoseUpdates(
                version=self.pose_version,
                kf_ids=np.array(moved, dtype=np.int64),
                poses=np.stack([self.sent_poses[k] for k in moved]),
            )
        self._last_pose_send = now
        self._note_issued()
        for peer in self.live_peers():
            self._send(peer, msg)

    def _poses_as_sent(self):
        """Every keyframe pose as last sent, at the current pose version (None before the
        first PoseUpdates): what a (re)joining peer needs, whose record of this agent
        restarts at version 0 (a partition's updates are lost, and once SLAM is over no
        pose moves to send them again, so its SlamOver's pose version would never be
        met). Called under self.lock."""
        from protocol.messages import PoseUpdates

        with self._pose_lock:
            if self.pose_version < 1 or not self.sent_poses:
                return None
            ids = sorted(self.sent_poses)
            return PoseUpdates(
                version=self.pose_version,
                kf_ids=np.array(ids, dtype=np.int64),
                poses=np.stack([self.sent_poses[k] for k in ids]),
            )

    def _take_snapshot(self) -> None:
        version = int(self.pipeline.field_version())
        with self.lock:
            if self.snapshot is not None and self.snapshot[0] == version:
                return
        if version < 1:
            return
        state = {k: np.array(v, copy=True) for k, v in self.pipeline.field_state().items()}
        self._note_issued(version)  # on disk before any peer can be served it
        with self.lock:
            self.snapshot = (version, state)
            self.progress.map_version = version

    # ------------------------------------------------------------------ resume
    def _save_resume_state(self, next_frame: int, force: bool) -> None:
        """resume/state.pt every agent.resume_every_s of SLAM, between two steps, so the
        pipeline, tracker and keyframe lists agree on next_frame."""
        if not self.resume.due(next_frame, force):
            return
        with self.lock:
            own = {
                "my_kfs": dict(self.my_kfs),
                "sent_poses": dict(self.sent_poses),
                "pose_version": self.pose_version,
                "pose_update_batches": self.progress.pose_update_batches,
            }
        dt = self.resume.save(
            next_frame,
            pipeline=self.pipeline.snapshot(),
            loops=self.loops.state_dict() if self.loops is not None else None,
            daemon=own,
        )
        log.info("agent %d: resume state at frame %d (%.2f s)", self.agent, next_frame, dt)

    def _note_issued(self, weights_version: int | None = None) -> None:
        """resume/issued.json: the highest weights and pose versions ever offered to a
        peer, so a resumed agent numbers past them (a peer holding one of them then gets
        a full snapshot, never a delta against a base that no longer exists)."""
        if self.resume.every_s <= 0:
            return

        with self.lock:  # called from the SLAM thread only: one writer
            if weights_version is not None:
                self._issued_weights = max(self._issued_weights, weights_version)
            doc = {"weights": self._issued_weights, "poses": self.pose_version}
        save_json_atomic(self.resume_dir / "issued.json", doc)

    def restore(self, state: dict) -> None:
        """Continue from a resume/state.pt (--resume): the pipeline and tracker, the loop
        manager, own keyframes as sent, and the frame to go on from; versions continue
        above those issued before the crash (resume/issued.json)."""
        with restoring(self.resume.path):
            self.pipeline.restore(state["pipeline"])
            if self.loops is not None and state["loops"] is not None:
                self.loops.load_state_dict(state["loops"])
            own = state["daemon"]
        issued = {"weights": 0, "poses": 0}
        try:
            issued.update(json.loads((self.resume_dir / "issued.json").read_text()))
        except (OSError, ValueError):
            pass  # nothing issued after the state: its own versions are the highest
        self.pipeline.skip_versions_to(int(issued["weights"]))
        with self.lock:
            self.my_kfs, self.sent_poses = dict(own["my_kfs"]), dict(own["sent_poses"])
            self.pose_version = max(int(own["pose_version"]), int(issued["poses"]))
            self.progress.pose_update_batches = int(own["pose_update_batches"])
            self.progress.keyframes = len(self.my_kfs)
            self.progress.frame = self._start_frame = int(state["next_frame"])
            self.resume.saved_at = self._start_frame
        self._take_snapshot()  # peers asking now get the restored field (a new version)
        log.info(
            "agent %d: resumed at frame %d of %d", self.agent, self._start_frame, len(self.sequence)
        )

    # ------------------------------------------------------------------ fusion
    def _peer_frames(self) -> dict[int, np.ndarray]:
        """Agent -> T(own frame -> global) of this agent's component (registration)."""
        if self.loops is None:
            return {}
        with self.loops.lock:
            return {a: T.copy() for a, T in self.loops.solution.T_to_global.items()}

    def _fuse(self, final: bool = False) -> int:
        """After a mapped keyframe: a distillation round with each registered peer whose
        field changed enough since the last (mcnd.collab.fusion), in the SLAM thread; with
        final (the sequence is done, SLAM has stopped), whatever the interval. Returns the
        rounds run."""
        if self.fusion is None:
            return 0
        ran = 0
        frames = self._peer_frames()
        for peer in sorted(frames):
            if peer == self.agent or self.agent not in frames or not self.pair_verified(peer):
                continue
            rec = self.record(peer)
            with self.lock:
                held, poses = rec.weights, dict(rec.kf_poses)
            if held is None:
                continue
            if held.version != self.fusion.version_of(peer):
                self.fusion.set_peer_weights(peer, held.tensors, int(held.version))
            self.fusion.set_peer_keyframes(peer, poses)
            if self.refine_rays > 0 and (final or self.refine_at == "weights"):
                self._refine_edges(peer, final)  # before this round's distillation
                frames = self._peer_frames()
            if not self.fusion.due(peer, any_time=final):
                continue
            p = self.pipeline
            rnd = self.fusion.run_round(
                peer, p.chain, p.renderer, p.store, frames[self.agent], frames[peer]
            )
            if rnd.result is not None:
                ran += 1
                p.mark_field_changed()
                if not final:
                    focus = self.fusion.focus(peer, p.chain)
                    with self.lock:
                        self._focus[peer] = focus
                log.info(
                    "agent %d: distilled towards %d over %d voxels: %.2f -> %.2f cm",
                    self.agent,
                    peer,
                    rnd.region_voxels,
                    rnd.result.disagreement_before_cm,
                    rnd.result.disagreement_after_cm,
                )
        return ran

    def _refine_edges(self, peer: int, final: bool = False) -> None:
        """Refine this agent's edges with `peer` by the consistency loss
        (mcnd.collab.consistency): own field vs the peer's (its weights as held by fusion)
        on rays of the edge's own keyframe; the loop manager keeps the outcome. Each edge
        once: at the final round by default (refine_at "end": the fields are mature, the
        links closed, so nothing is sent; this agent's global_traj.txt and frames.json use
        it), or once the peer's weights are first held (refine_at "weights"). Measured
        (bench/collab.py): young fields pull T wrong, and distillation at a wrongly refined
        T makes the fields agree there, so later refinements follow the error; off by
        default (agent.loop_refine_rays = 0) until a refinement is shown to help."""
        import torch

        from mcnd.collab.consistency import keyframe_rays, refine_registration

        pf = self.fusion.peers.get(peer)
        if pf is None:
            return
        p = self.pipeline
        gen = torch.Generator().manual_seed(self.agent * 1000 + peer)
        for key, kf, T in self.loops.refine_todo(peer):
            slot = p.store.slot_of(kf)
            if slot is None:
                continue
            o, d, dep = keyframe_rays(p.store, [slot], self.refine_rays, gen, self.fusion.K)

            def own_q(x, with_color=True, color_mask=None):
                return p.chain.query(x, None, with_color, color_mask)

            def peer_q(x, with_color=True, color_mask=None, c=pf.chain):
                return c.query(x, None, with_color, color_mask)

            res = refine_registration(
                own_q, peer_q, T, o, d, dep, p.renderer, self.fusion.truncation_m
            )
            out = self.loops.set_refinement(key, res)
            if not final:
                self._send_all(out)
            log.info(
                "agent %d: edge %s refined by the consistency loss: %s (%.2f cm, %.2f deg,"
                " loss %.4f -> %.4f, %d iters, %.1f s)%s",
                self.agent, key, "accepted" if res.accepted else "kept the check's T",
                res.delta_m * 100, res.delta_deg, res.loss_before, res.loss_after,
                res.iters, res.seconds, f" [{res.reason}]" if res.reason else "",
            )  # fmt: skip

    # ------------------------------------------------------------------ live view
    def _view_step(self, frame: Any, res: Any) -> None:
        """The step in the live view: own frame always, the global frame once registered."""
        from mcnd.viz.rerun_view import log_step

        K = self.sequence.intrinsics.K
        log_step(self.view, frame, res, K)
        frames = self._peer_frames()
        if len(frames) > 1 and self.agent in frames:
            pose = frames[self.agent] @ np.asarray(res.pose)
            self.view.camera(res.index, pose, K, state=res.track_state, frame_name="global")

    def _view_network(self) -> None:
        """Per-channel link rates and new inter-agent loop edges (report thread)."""
        now = self.elapsed()
        for l in self.links.all():
            t = l.totals(series=False)
            sent = {c: v.sent_bytes for c, v in t.channels.items()}
            prev = self._view_prev.get(t.remote)
            if prev is not None and now > prev[0]:
                for c, b in sent.items():
                    self.view.link_rate(now, t.remote, c, (b - prev[1].get(c, 0)) / (now - prev[0]))
            self._view_prev[t.remote] = (now, sent)
        if self.loops is None:
            return
        frames = self._peer_frames()
        for e in self.loops.frames_doc()["edges"]:
            key = (e["a"], e["kf_a"], e["b"], e["kf_b"])
            if key in self._viewed_edges or e["a"] not in frames or e["b"] not in frames:
                continue
            ends = []
            for agent, kf in ((e["a"], e["kf_a"]), (e["b"], e["kf_b"])):
                if agent == self.agent:
                    pose = self.own_pose(kf)
                else:
                    with self.lock:
                        pose = (
                            self.records[agent].kf_poses.get(kf) if agent in self.records else None
                        )
                ends.append(None if pose is None else (frames[agent] @ pose)[:3, 3])
            if all(p is not None for p in ends):
                self._viewed_edges.add(key)
                other = e["b"] if e["a"] == self.agent else e["a"]
                self.view.loop_edge(self.progress.frame, other, ends[0], ends[1])

    def write_global_mesh(self) -> None:
        """global_mesh.ply: the own field where this agent observed, the registered peers'
        fields (from the weights received) where they did, blended, in the global frame.
        The peers' depth never crossed the network: what a peer saw is the first surface
        of its field along the rays of its keyframes (Fusion.rendered_views), less the
        points the own sensor saw through (global_mesh_carve_m: floaters of the peer's
        field, on which its rendered rays stop). Measured (bench/fusion.py, the same run
        folder offline): Comp 1.108 -> 1.098 cm, Acc 0.894 -> 0.886; the peer's real depth
        (`mcnd merge`) gives 1.086 / 0.850."""
        from mcnd.collab.distill import FrameQuery
        from mcnd.collab.globalmap import (
            AgentView,
            blended_mesh,
            free_space_votes,
            observed_support,
        )
        from mcnd.collab.merge import grid_K
        from mcnd.collab.region import DepthViews

        if self.global_mesh_voxel_m <= 0 or self.fusion is None:
            return
        frames = self._peer_frames()
        if self.agent not in frames or len(frames) < 2:
            return  # not registered with anyone: mesh.ply is the whole map
        p, fu = self.pipeline, self.fusion
        for peer in frames:  # the latest weights, even if no round used them
            rec = self.records.get(peer)
            if peer != self.agent and rec is not None and rec.weights is not None:
                if rec.weights.version != fu.version_of(peer):
                    fu.set_peer_weights(peer, rec.weights.tensors, int(rec.weights.version))
                fu.set_peer_keyframes(peer, dict(rec.kf_poses))
        T_own = frames[self.agent]
        far = fu.sensor_far(p.store)
        own_c2w = np.stack([T_own @ p.store.pose(i) for i in range(len(p.store))])
        own_depth = p.store.depth_images().cpu().numpy()

        def own_q(x, with_color=True, color_mask=None):
            return p.chain.query(x, None, with_color, color_mask)

        st, tr = p.store.stride, fu.truncation_m
        parts = [
            AgentView(
                self.agent, FrameQuery(own_q, np.linalg.inv(T_own)), own_c2w, fu.K,
                fu.width, fu.height, 0.1, far, DepthViews(own_depth, st, st // 2, tr),
            )
        ]  # fmt: skip
        for peer, pf in sorted(fu.peers.items()):
            if peer not in frames or not pf.kf_poses:
                continue
            T = frames[peer]
            c2w_p, depth_p = fu.rendered_views(
                peer,
                p.store.uv,
                p.store.grid_hw,
                far,
                max_views=self.global_mesh_peer_views,
                step=self.global_mesh_peer_step,
            )

            def peer_q(x, with_color=True, color_mask=None, c=pf.chain):
                return c.query(x, None, with_color, color_mask)

            c2w_g = T[None] @ c2w_p
            parts.append(
                AgentView(
                    peer, FrameQuery(peer_q, np.linalg.inv(T)), c2w_g, fu.K,
                    fu.width, fu.height, 0.1, far, DepthViews(depth_p, st, st // 2, tr),
                )
            )  # fmt: skip
        if len(parts) < 2:
            return
        pts, views = observed_support(parts)
        carved = 0
        if self.global_mesh_carve_m > 0:
            # a peer's field can hold floaters in front of what it saw; its rendered depth
            # stops on them, so they would count as observed surface and stay in the mesh.
            # Where the own sensor's rays went past such a point, it is free space: not kept.
            n_own = int((own_depth > 0).sum())  # observed_support: own points come first
            free = free_space_votes(
                pts[n_own:], own_c2w, own_depth, grid_K(fu.K, st), self.global_mesh_carve_m
            )
            carved = int((free > 0).sum())
            pts = np.concatenate([pts[:n_own], pts[n_own:][free == 0]])
        mesh = blended_mesh(
            parts, pts, views, self.global_mesh_voxel_m, fu.truncation_m,
            keep_near_m=self.global_mesh_keep_m,
        )  # fmt: skip
        mesh.write_ply(self.run_dir / "global_mesh.ply")
        log.info(
            "agent %d: global_mesh.ply from agents %s, %d vertices (%d peer surface points"
            " carved by own depth)",
            self.agent,
            [q.agent for q in parts],
            len(mesh.vertices),
            carved,
        )

    # ------------------------------------------------------------------ net
    def _on_sample(self, m: WireMessage) -> None:
        """zenoh callback: count, reassemble, enqueue."""
        try:
            pk = self.keys.parse_key(m.key)
        except Exception:
            with self.lock:
                self.bad_unknown += 1
            self.links.drops.note(None, "key", f"not an mcnd key: {m.key[:80]}")
            return
        if pk.dst != self.agent or pk.swarm != self.swarm:
            return
        payload = self.links.receive(pk.src, pk.channel, m)
        if payload is not None and not self.inbox.put_msg(pk.src, pk.channel, payload):
            self.links.drops.note(pk.src, "inbox_full", f"{pk.channel}, {len(payload)} B")

    def _on_query(self, req: Request) -> None:
        """zenoh callback: enqueue."""
        self.inbox.put(("query", req))

    def _net_loop(self) -> None:
        while True:
            item = self.inbox.get()
            if item is None:
                return
            try:
                if isinstance(item, PeerEvent):
                    self._on_peer(item)
                elif item[0] == "msg":
                    self._on_message(*item[1:])
                elif item[0] == "query":
                    self._on_weights_query(item[1])
            except Exception:
                log.exception("agent %d: net worker", self.agent)

    def _on_peer(self, ev: PeerEvent) -> None:
        from protocol.messages import Hello

        rec = self.record(ev.agent)
        link = self.links.get(ev.agent)
        if ev.joined:
            log.info("agent %d: peer %d joined", self.agent, ev.agent)
            with self.lock:
                rec.live, rec.joins = True, rec.joins + 1
                rec.hello_since_join = False
            link.up()
            with self.lock:
                t = self._pullers.get(ev.agent)
                if t is None or not t.is_alive():
                    t = threading.Thread(
                        target=self._weights_loop,
                        args=(ev.agent,),
                        name=f"weights-{ev.agent}",
                        daemon=True,
                    )
                    self._pullers[ev.agent] = t
                    t.start()
            with self.lock:
                hello = Hello(
                    agent=self.agent,
                    swarm=self.swarm,
                    host=socket.gethostname(),
                    pid=os.getpid(),
                    started_unix=self.started_unix,
                    preset=self.preset,
                    map_version=self.progress.map_version,
                    n_keyframes=len(self.my_kfs),
                    budget_Bps=float(min(link.rate, 1e15)),
                    software=_version(),
                )
                backlog = sorted(self.my_kfs)
                poses = self._poses_as_sent()
            self._send(ev.agent, hello)
            if backlog:
                self._send(ev.agent, self._kf_batch(backlog))
            if poses is not None:  # its record restarts at version 0: the latest, at once
                self._send(ev.agent, poses)
            if self.loops is not None:
                self._send_all(self.loops.peer_joined(ev.agent))
            self.endgame.peer_joined(ev.agent)  # a newcomer hears afresh what is final
            self._wrap_up()
        else:
            log.info("agent %d: peer %d left; its transfers are abandoned", self.agent, ev.agent)
            done = self._done_with(ev.agent)  # before its pose version is forgotten
            with self.lock:
                rec.live, rec.leaves = False, rec.leaves + 1
                rec.pose_version_at_leave = rec.pose_version
                rec.pose_version = 0  # a new process numbers its pose updates afresh
                self.encoders.pop(ev.agent, None)  # it will ask from its own version again
            if self.loops is not None:
                self.loops.peer_left(ev.agent)
            self.endgame.peer_left(ev.agent, done)
            link.down()

    def _on_message(self, src: int, channel: str, payload: bytes) -> None:
        from protocol import CHANNEL_MAX_BYTES, ProtocolError, decode
        from protocol.messages import (
            Hello,
            KeyframeDescriptors,
            PoseUpdates,
            SlamOver,
        )

        rec = self.record(src)
        try:
            env = decode(payload, max_bytes=CHANNEL_MAX_BYTES[channel], channel=channel)
            if env.src != src:
                raise ProtocolError(f"frame says src {env.src}, key says {src}", "src_mismatch")
            if isinstance(env.msg, Hello):  # a new process numbers its messages afresh
                self._restarted(src, env.msg)
            if not self.links.get(src).accept_seq(channel, env.seq):
                raise ProtocolError(f"{channel} seq {env.seq} already seen or too old", "replay")
        except ProtocolError as e:
            with self.lock:
                rec.bad(str(e))
            self.links.drops.note(src, e.reason, f"{channel}: {e}")  # logged at a bounded rate
            return
        msg = env.msg
        with self.lock:
            rec.msgs[msg.TYPE] = rec.msgs.get(msg.TYPE, 0) + 1
            if isinstance(msg, Hello):
                rec.hello = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
                rec.hello_since_join = True
            elif isinstance(msg, KeyframeDescriptors):
                from protocol.messages import poses_as_matrices

                poses = poses_as_matrices(msg.poses)
                rec.desc_method = msg.method
                ids = msg.kf_ids.tolist()
                for j, kf in enumerate(ids):
                    rec.kf_poses[kf] = poses[j]
                    rec.kf_frames[kf] = (int(msg.frame_indices[j]), float(msg.timestamps[j]))
                if len(ids):
                    rec.desc_bytes = int(msg.descriptors[0].nbytes)
                descs = {int(k): msg.descriptors[j] for j, k in enumerate(ids)}
                if self.loops is not None and msg.method == self.descriptor_method:
                    # held once, by the loop manager (rows of one array a peer, copied
                    # in; the record held an array a keyframe, shared with it)
                    self.loops.add_peer_keyframes(
                        src, descs, {int(k): poses[j] for j, k in enumerate(ids)}
                    )
                else:  # nobody searches them: the record keeps them (peers/*.npz)
                    from mcnd.collab.loops import PeerDescriptors

                    if rec.kf_desc is None:
                        rec.kf_desc = PeerDescriptors()
                    rec.kf_desc.update(descs)
            elif isinstance(msg, PoseUpdates):
                from protocol.messages import poses_as_matrices

                if msg.version > rec.pose_version:
                    rec.pose_version = msg.version
                    for kf, T in zip(
                        msg.kf_ids.tolist(), poses_as_matrices(msg.poses), strict=True
                    ):
                        rec.kf_poses[kf] = T
                    if self.loops is not None:
                        self.loops.set_peer_poses(
                            src,
                            dict(
                                zip(msg.kf_ids.tolist(), poses_as_matrices(msg.poses), strict=True)
                            ),
                        )
        if isinstance(msg, SlamOver):
            self.endgame.on_slam_over(src, msg.weights_version, msg.pose_version, msg.done)
            rec.pull_now.set()  # its final field: pull it now, not at the schedule
            self._wrap_up()
        if channel == "loop" and self.loops is not None:
            try:
                replies = self.loops.on_message(src, msg)
            except Exception as e:  # a packet that breaks the check is a bad packet
                log.exception("agent %d: loop message from %d", self.agent, src)
                with self.lock:
                    rec.bad(f"loop {msg.TYPE}: {type(e).__name__}: {e}")
                return
            self._send_all(replies)

    def _restarted(self, src: int, hello: Any) -> bool:
        """A hello from a new process of a live peer whose leave zenoh never showed
        (mcnd.net.peers.restarted): handled as its old session leaving and the new one
        joining (transfers abandoned, sequence numbers and versions afresh, this agent's
        hello and keyframes sent to the new process)."""
        from mcnd.net.peers import restarted

        rec = self.record(src)
        with self.lock:
            if not rec.live or not restarted(rec.hello, hello, rec.hello_since_join):
                return False
            rec.restarts += 1
        log.info("agent %d: peer %d restarted (pid %d), its old session unseen gone",
                 self.agent, src, hello.pid)  # fmt: skip
        self._on_peer(PeerEvent(src, False))
        self._on_peer(PeerEvent(src, True))
        return True

    def _on_weights_query(self, req: Request) -> None:
        from mcnd.collab.fusion import budgeted_reply
        from protocol import ProtocolError, encode

        try:
            since, peer = self.keys.parse_weights_query(
                {k: v for k, v in req.params.items() if k in ("since", "for")}
            )
        except ProtocolError as e:
            with self.lock:
                self.bad_unknown += 1
            self.links.drops.note(None, e.reason, f"weights query {req.params}: {e}")
            req.finish()
            return
        if not self.peers.is_live(peer):  # no link, encoder or mirror for made-up agents
            self.links.drops.note(None, "key", f"weights query for agent {peer}, not live")
            req.finish()
            return
        link = self.links.get(peer)
        link.count_received(
            "control", len(req.key) + sum(len(k) + len(v) + 2 for k, v in req.params.items())
        )
        if not self.pair_verified(peer):
            with self.lock:
                self.queries_refused += 1
            req.finish()  # no verified overlap with this peer: no weights
            return
        with self.lock:
            snap = self.snapshot
            enc = self.encoders.get(peer)
            if enc is None:
                enc = self.encoders[peer] = self.new_encoder()
        if snap is None:
            with self.lock:
                self.queries_empty += 1
            req.finish()  # nothing mapped yet: no reply, the peer asks again later
            return
        version, state = snap
        # the coarser form where one exists: a float16 full snapshot when a float32
        # one could not cross the link within a weights period
        fp32_bytes = sum(4 * np.size(v) for v in state.values())
        slow = fp32_bytes / link.rate > self.weights_period_s and not enc.always_full
        enc.full_dtype = "float16" if slow else "float32"
        with self.lock:
            final = self._slam_over
            focus = None if final else self._focus.get(peer)
            budget = self.budgets.get(peer)
            if budget is None:
                budget = self.budgets[peer] = self.new_budget()
        try:  # the run's weights budget for this peer (mcnd.collab.fusion.budgeted_reply)
            seq = self._next_seq(peer, "weights")
            out = budgeted_reply(
                enc, budget, state, version, since, focus, final,
                lambda m: encode(m, src=self.agent, seq=seq),
            )  # fmt: skip
        except Exception:
            req.finish()  # end the query now rather than leave the peer waiting its timeout
            raise
        if out is None:  # held back (budget, or the overlap did not move): asked again later
            with self.lock:
                self.queries_held += 1
                warn = final and peer not in self._final_held
                self._final_held.add(peer)
            if warn:  # never silently: the peer's wait for this field is bounded, not met
                log.warning("agent %d: the final field for agent %d does not fit its weights"
                            " budget (%.0f kB left of %.0f kB, %d submap(s)): not sent",
                            self.agent, peer, budget.left() / 1e3, budget.total() / 1e3,
                            budget.units)  # fmt: skip
            req.finish()
            return
        payload = out[1]
        link.reply(req, "weights", self.keys.weights_key(self.swarm, self.agent), payload)
        with self.lock:
            self.queries_answered += 1

    # ------------------------------------------------------------------ weights
    def _weights_loop(self, peer: int) -> None:
        """One puller per live peer, so a peer that vanishes mid-transfer stalls only itself.

        It wakes every weights_period_s; it pulls when the schedule's period has passed
        since the last pull, or at once when this agent's SLAM has just ended."""
        rec = self.record(peer)
        sched = self.pull_schedule() if self.pull_schedule is not None else None
        period, last, over = self.weights_period_s, -math.inf, False
        while not self.finished.is_set():
            rec.pull_now.wait(self.weights_period_s)  # or earlier: the peer's SlamOver
            rec.pull_now.clear()
            with self.lock:
                if self.finished.is_set():
                    return
                if not rec.live or self._pullers.get(peer) is not threading.current_thread():
                    return
                ended = self.progress.state in ("lingering", "stopping", "done")
                held = int(rec.weights.version) if rec.weights is not None else 0
            if not self.pair_verified(peer):
                continue  # weights flow only once this pair has a verified overlap
            now = time.monotonic()
            final_due = self.endgame.pull_due(peer, held)  # its final field is not held yet
            if now - last < period - 1e-3 and not (ended and not over) and not final_due:
                continue
            over = over or ended
            try:
                got = self._pull_weights(peer)
            except Exception:  # a transport error: try again next period
                log.exception("agent %d: pulling weights from %d", self.agent, peer)
                got = 0
            last = time.monotonic()
            if sched is not None:
                d = self.fusion.last_disagreement_cm(peer) if self.fusion is not None else None
                period = sched.next(got, d, final=ended)
            self._wrap_up()

    def _pull_weights(self, peer: int) -> int:
        """One query for the peer's weights since the version held; the reply bytes."""
        from protocol import CHANNEL_MAX_BYTES, ProtocolError, decode
        from protocol.deltas import apply

        rec = self.record(peer)
        held = rec.weights
        since = int(held.version) if held is not None else 0
        link = self.links.get(peer)
        key = self.keys.weights_key(self.swarm, peer)
        params = {"since": str(since), "for": str(self.agent)}
        got = 0
        for payload in link.request(key, params, "weights", timeout_s=self.query_timeout_s):
            got += len(payload)
            try:
                env = decode(payload, max_bytes=CHANNEL_MAX_BYTES["weights"], channel="weights")
                if env.src != peer:
                    raise ProtocolError(f"weights from {env.src}, asked {peer}", "src_mismatch")
                new = apply(held, env.msg)
            except ProtocolError as e:
                with self.lock:
                    rec.bad(str(e))
                    rec.weights_failures += 1
                    rec.weights = None  # ask for a full snapshot next time
                self.links.drops.note(peer, e.reason, f"weights reply: {e}")
                return got
            with self.lock:
                rec.msgs[env.msg.TYPE] = rec.msgs.get(env.msg.TYPE, 0) + 1
                if new.version != since:
                    rec.weights_updates += 1
                rec.weights = new
                rec.weights_bytes += len(payload)
                rec.last_weights_s = round(self.elapsed(), 3)
                if len(rec.weights_replies) < 500:
                    rec.weights_replies.append(
                        [rec.last_weights_s, env.msg.TYPE, len(payload), int(new.version)]
                    )
                if rec.first_weights_s is None:
                    rec.first_weights_s = rec.last_weights_s
            held = new
        return got

    # ------------------------------------------------------------------ reports
    def _trim_heap(self) -> None:
        """The freed C heap of every thread back to the OS; the RSS left (what is in use,
        plus what the SLAM step holds right then) goes to status.json: flatter than a
        sample of the RSS, which holds a frame's freed temporaries too (bench/soak.py)."""
        from mcnd.agent.pipeline import rss_mb, trim_heap

        trim_heap()
        self._trimmed = (time.monotonic(), rss_mb())
        # no data_in_use here: this is the report thread, and walking the map's, the
        # store's or the fusion's tensors while the SLAM or net thread runs torch ops on
        # them (the GIL released) crashed a daemon in libtorch_python (SIGSEGV at the end
        # phase, test_launch_three_kill9_and_sigterm); the SLAM loop's own trims count it

    def _slam_stepping(self) -> bool:
        """Whether the SLAM loop is between its first and last frame."""
        return self._slam_started is not None and self._slam_ended is None

    @property
    def rss_trimmed_mb(self) -> float | None:
        """RSS (MB) just after the latest heap trim, the daemon's or its SLAM loop's."""
        trims = [self._trimmed, getattr(self.pipeline, "last_trim", None)]
        trims = [tr for tr in trims if tr is not None]
        return max(trims)[1] if trims else None

    def data_at_trim(self) -> dict:
        """status.json's data in use at the SLAM loop's last heap trim (its own thread,
        between two frames): data_mb (memprobe.data_bytes' total of the pipeline),
        data_by_kind_mb, malloc_used_mb (glibc's heap in use), rss_anon_trimmed_mb (the
        anonymous RSS then: without code pages); {} before the first. The data count, read
        now, what the daemon holds by design beside the pipeline, each buffer once and
        each kind only where there is some: served_weights (the snapshot of the field
        served to peers), peer_weights (the peers' fields received; a fusion's copy of a
        peer's field is built on these arrays), peer_mirrors (per peer, what it holds of
        this agent's field: the delta encoder's base and newest version),
        fusion_optimiser (the distillation's Adam moments, dropped after the last round),
        loops (what the inter-agent loop closure works on: the own keyframes' descriptors
        and check features, the peers' keyframe descriptors and poses)."""
        from mcnd.agent.memprobe import unique_bytes

        p = self.pipeline
        if getattr(p, "last_trim", None) is None or not getattr(p, "last_trim_data", None):
            return {}
        d = p.last_trim_data
        with self.lock:
            snap = self.snapshot
            received = [r.weights for r in self.records.values() if r.weights is not None]
            peer_kfs = [a for r in self.records.values() for a in r.kf_poses.values()]
            peer_kfs += [a for r in self.records.values() if r.kf_desc for a in r.kf_desc.arrays()]
            encoders = list(self.encoders.values())
        seen: set = set()
        extra = {
            "served_weights": unique_bytes(snap[1].values() if snap else (), seen),
            "peer_weights": unique_bytes((a for w in received for a in w.tensors.values()), seen),
            "peer_mirrors": unique_bytes((a for e in encoders for a in e.held_arrays()), seen),
            "fusion_optimiser": unique_bytes(
                self.fusion.optimizer_tensors() if self.fusion is not None else (), seen
            ),
            "loops": unique_bytes(
                [*(self.loops.held_arrays() if self.loops is not None else ()), *peer_kfs], seen
            ),
        }
        d = {**d, "data": {**d["data"], **{k: v for k, v in extra.items() if v}}}
        return {
            "data_mb": round(sum(d["data"].values()) / 1e6, 2),
            "data_by_kind_mb": {k: round(v / 1e6, 3) for k, v in sorted(d["data"].items())},
            "malloc_used_mb": round(d["malloc_used"] / 1e6, 1),
            **({"rss_anon_trimmed_mb": round(d["rss_anon"], 1)} if "rss_anon" in d else {}),
        }

    def _memory_sample(self, final: bool = False, stage: str = "") -> None:
        try:
            doc = self.memprobe.sample(self, self.progress.frame, self.elapsed(), final, stage)
            log.info("agent %d: memory.jsonl at frame %d (RSS %.0f MB, walk %.1f s)",
                     self.agent, doc["frame"], doc["rss_mb"], doc["walk_s"])  # fmt: skip
        except Exception:
            log.exception("agent %d: memory probe", self.agent)

    def _report_loop(self) -> None:
        next_stats = 0.0
        while not self.finished.wait(self.report_period_s):
            try:
                self.write_reports(final=False)
                if self.pipeline.mcfg.heap_trim_every > 0 and not self._slam_stepping():
                    # while SLAM steps, its own trims every heap_trim_every frames free
                    # every thread's heap: a trim every report period would hand back the
                    # pages the next frame allocates again (3-6x the page faults, ~5 % CPU)
                    self._trim_heap()
                if self.view is not None:
                    self._view_network()
                if self.elapsed() >= next_stats:
                    self.publish_stats()
                    next_stats = self.elapsed() + self.stats_period_s
            except Exception:
                log.exception("agent %d: report", self.agent)

    def status_doc(self) -> dict:
        with self.lock:
            p = self.progress
            tot = [l.totals(series=False) for l in self.links.all()]
            return {
                "agent": self.agent,
                "swarm": self.swarm,
                "pid": os.getpid(),
                "zid": str(getattr(self.transport, "zid", "")),  # a restart gets a new one
                "state": p.state,
                "frame": p.frame,
                "n_frames": p.n_frames,
                "keyframes": p.keyframes,
                "map_version": p.map_version,
                "pose_update_batches": p.pose_update_batches,
                "peers": self.live_peers(),
                "sent_bytes": sum(t.sent_bytes for t in tot),
                "recv_bytes": sum(t.recv_bytes for t in tot),
                "t_s": round(self.elapsed(), 3),
                **self._usage(),
                "error": p.error,
                **self._loop_status(),
            }

    def _usage(self) -> dict:
        """This process's CPU seconds and peak RSS so far, and the SLAM loop's wall seconds
        (waiting for peers excluded; to the last frame once the sequence is done)."""
        import resource

        ru = resource.getrusage(resource.RUSAGE_SELF)
        t0, t1 = self._slam_started, self._slam_ended
        slam_s = None if t0 is None else (t1 if t1 is not None else time.monotonic()) - t0
        return {
            "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
            "max_rss_mb": round(ru.ru_maxrss / 1024, 1),  # kB on Linux
            "rss_trimmed_mb": None
            if self.rss_trimmed_mb is None
            else round(self.rss_trimmed_mb, 1),
            **self.data_at_trim(),
            "slam_s": None if slam_s is None else round(slam_s, 2),
        }

    def _loop_status(self) -> dict:
        if self.loops is None:
            return {}
        d = self.loops.frames_doc()
        return {
            "loops": d["counts"],
            "global_frame": {"root": d["root"], "component": d["component"]},
        }

    def write_status(self) -> None:
        write_json_atomic(self.run_dir / "status.json", self.status_doc())

    def write_reports(self, final: bool) -> None:
        if final:  # before frames.json, which carries its stage two
            self.write_global_traj()
        doc = self.links.report(self.agent)
        doc["final"] = final
        if self.loops is not None:
            doc["loops"] = self.loops.counts_doc()
            fd = self.loops.frames_doc()
            if self.stage_two_result is not None:  # global_traj.txt's stage two, last written
                fd["stage_two"] = self.stage_two_result.to_json()
            write_json_atomic(self.run_dir / "frames.json", fd)
        if self.fusion is not None:
            write_json_atomic(self.run_dir / "fusion.json", self.fusion.report())
        write_json_atomic(self.run_dir / "links.json", doc)
        for a in self.links.drops.peers():  # a sender whose every message was dropped
            if a is not None:
                self.record(a)
        with self.lock:
            drops = self.links.drops  # counts by reason, at the link and the decoder
            recs = {a: {**r.to_json(), "dropped": drops.counts(a)} for a, r in self.records.items()}
            extra = {
                "queries_answered": self.queries_answered,
                "queries_empty": self.queries_empty,
                "queries_refused": self.queries_refused,
                "queries_held": self.queries_held,
                # of those, held back by the budget without an encode (WeightsBudget.can_skip)
                "queries_held_unencoded": sum(b.skipped_encodes for b in self.budgets.values()),
                "weights_budgets": {str(a): b.report() for a, b in self.budgets.items()},
                "bad_unknown": self.bad_unknown,
                "dropped_unknown": self.links.drops.counts(None),
            }
        for a, r in recs.items():
            write_json_atomic(self.run_dir / "peers" / f"agent{a}.json", r)
        write_json_atomic(self.run_dir / "peers" / "summary.json", {"agent": self.agent, **extra})
        self.write_status()
        if final:
            self._save_peer_arrays()

    def write_global_traj(self) -> None:
        """global_traj.txt: traj.txt (own frame, every frame) moved into the global frame,
        then (stage two) bent to the inter-agent edges with lower-id peers; its outcome
        (stage_two_result) goes into the frames.json written next."""
        from mcnd.collab.stagetwo import anchors_from_edges, bend_to_anchors
        from mcnd.eval.trajectory import read_trajectory, write_tum

        src = self.run_dir / "traj.txt"
        if self.loops is None or not src.exists():
            return
        t = read_trajectory(src)
        G = self.loops.T_to_global()
        poses = G[None] @ t.poses
        if self.stage_two is not None:
            doc = self.loops.frames_doc()
            with self.lock:
                kf_frame = {k: v[0] for k, v in self.my_kfs.items()}
                peer = {a: dict(r.kf_poses) for a, r in self.records.items()}
            T_all = {int(a): np.asarray(T) for a, T in doc["T_to_global_all"].items()}
            anchors = anchors_from_edges(self.agent, doc["edges"], kf_frame, peer, T_all)
            kfs = np.array(sorted(kf_frame.values()), dtype=np.int64)
            res = bend_to_anchors(t.poses, G, kfs, anchors, self.stage_two)
            poses, self.stage_two_result = res.poses, res
        write_tum(self.run_dir / "global_traj.txt", poses, t.timestamps)

    def _save_peer_arrays(self) -> None:
        with self.lock:
            recs = list(self.records.values())
        for r in recs:
            ids = desc = None
            if self.loops is not None and r.desc_method == self.descriptor_method:
                ids, desc = self.loops.peer_descriptors(r.agent)
            elif r.kf_desc is not None:
                with self.lock:
                    ids, desc = r.kf_desc.stacked()
            if ids is not None and len(ids):
                with self.lock:
                    poses = np.stack([r.kf_poses[k] for k in ids.tolist()])
                save_npz_atomic(
                    self.run_dir / "peers" / f"agent{r.agent}_keyframes.npz",
                    {"kf_ids": ids, "descriptors": desc, "poses": poses},
                )
            if r.weights is not None:
                save_npz_atomic(
                    self.run_dir / "peers" / f"agent{r.agent}_weights.npz",
                    {
                        "version": np.int64(r.weights.version),
                        **{f"t_{k}": v for k, v in r.weights.tensors.items()},
                    },
                )

    def publish_stats(self) -> None:
        from protocol import encode
        from protocol.messages import ChannelCount, LinkStats, PeerLink

        links = []
        for l in self.links.all():
            t = l.totals(series=False)
            links.append(
                PeerLink(
                    peer=t.remote,
                    budget_Bps=float(min(t.budget_Bps, 1e15)),
                    burst_bytes=float(t.burst_bytes),
                    sent_bytes=t.sent_bytes,
                    recv_bytes=t.recv_bytes,
                    deferred_bytes=t.deferred_bytes,
                    dropped_msgs=t.incomplete_msgs,
                    channels=[ChannelCount(channel=c, **vars(v)) for c, v in t.channels.items()],
                )
            )
        with self.lock:
            p = self.progress
            state, frame, n_frames, kfs = p.state, p.frame, p.n_frames, p.keyframes
            started = self._slam_started
        steps = self.pipeline.steps
        tracking = getattr(steps.last, "track_state", "ok") if steps else ""
        fps = frame / max(time.monotonic() - started, 1e-6) if started and frame else 0.0
        component = []
        if self.loops is not None:
            with self.loops.lock:
                component = [int(a) for a in self.loops.solution.component]
        msg = LinkStats(
            agent=self.agent,
            t_s=round(self.elapsed(), 3),
            links=links,
            state=state,
            frame=int(frame),
            n_frames=int(n_frames),
            keyframes=int(kfs),
            fps=round(float(fps), 3),
            tracking=str(tracking),
            component=component or [self.agent],
        )
        payload = encode(msg, src=self.agent, seq=self._next_seq(-1, "stats"))
        self.transport.put(self.keys.stats_key(self.swarm, self.agent), payload, channel="stats")


def _open_view(view: tuple | None, agent: int, swarm: str):
    """A LiveView from (rrd, addr, image_every), one recording id per swarm (so the agents
    of a swarm appear together in one viewer, or in one recording across their .rrd files)."""
    if view is None:
        return None
    from mcnd.viz.rerun_view import LiveView

    rrd, addr, every = view
    return LiveView(agent, rrd=rrd, addr=addr, image_every=every, recording_id=f"mcnd-{swarm}")


def _version() -> str:
    import mcnd

    return f"mcnd {mcnd.__version__}"


def run_agent(
    cfg: Any,
    sequence: Any,
    run_dir: str | Path,
    view: tuple | None = None,
    resume: bool = False,
) -> int:
    """Build a Daemon from a Config (the factory) and run it; the process exit code.

    Opens the zenoh session of `cfg.net`, one metered link per peer with the
    budget of `cfg.net` (per-peer overrides from `net.peer_budgets`), the
    pipeline of the landed single-agent SLAM with the tracker on the
    sequence without its GT poses (own frame: the first camera is the
    origin), the inter-agent LoopManager, and installs SIGINT/SIGTERM
    handlers that stop it cleanly. resume: continue from run_dir/resume/state.pt
    (InputError naming it when it is missing or does not fit).
    """
    import signal

    from mcnd.agent.malloc import numpy_hugepages, tune_malloc
    from mcnd.agent.pipeline import Pipeline, make_pose_source, setup_torch
    from mcnd.collab import descriptors
    from mcnd.collab.checkpacket import extract_features
    from mcnd.collab.fusion import PullSchedule, WeightsBudget
    from mcnd.collab.loops import LoopManager, LoopParams
    from mcnd.collab.stagetwo import StageTwoParams
    from mcnd.config import save_config
    from mcnd.errors import InputError
    from mcnd.net.links import parse_peer_budgets
    from mcnd.net.session import session_from_config
    from protocol import keys
    from protocol.deltas import DeltaEncoder
    from protocol.errors import ProtocolError

    net, ag, fc = cfg.net, cfg.agent, cfg.fusion
    try:
        keys.validate_swarm(net.swarm)
        keys.validate_agent(ag.agent_id)
    except ProtocolError as e:
        raise InputError("--swarm/--agent", str(e)) from None
    if not (np.isfinite(ag.fps) and ag.fps >= 0):
        raise InputError("agent.fps", f"must be >= 0 (0 = as fast as SLAM runs), got {ag.fps}")
    for name in ("loop_period_s", "loop_retry_s"):
        v = getattr(ag, name)
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"agent.{name}", f"must be > 0 seconds, got {v}")
    if not (np.isfinite(ag.resume_every_s) and ag.resume_every_s >= 0):
        raise InputError(
            "agent.resume_every_s", f"must be >= 0 (0 = never), got {ag.resume_every_s}"
        )
    if not (np.isfinite(ag.resume_max_share) and 0 <= ag.resume_max_share <= 1):
        raise InputError(
            "agent.resume_max_share", f"must be in [0, 1] (0 = no bound), got {ag.resume_max_share}"
        )
    if ag.loop_refine_at not in ("end", "weights"):
        raise InputError("agent.loop_refine_at", f"end or weights, got {ag.loop_refine_at!r}")
    if ag.loop_max_checks < 0:
        raise InputError("agent.loop_max_checks", f"must be >= 0, got {ag.loop_max_checks}")
    if fc.global_mesh_peer_step < 1:
        raise InputError(
            "fusion.global_mesh_peer_step", f"must be >= 1, got {fc.global_mesh_peer_step}"
        )
    mc = cfg.mapping
    for name in ("malloc_arena_max", "malloc_mmap_threshold_kb", "malloc_trim_threshold_kb"):
        if getattr(mc, name) < 0:
            raise InputError(
                f"mapping.{name}", f"must be >= 0 (0 = glibc's), got {getattr(mc, name)}"
            )
    sequence = WithoutGroundTruth(sequence)  # GT is for scoring afterwards, never for SLAM
    overrides = parse_peer_budgets(net.peer_budgets)
    run_dir = Path(run_dir)
    make_dirs(run_dir)
    save_config(cfg, run_dir / "config.toml")

    # before the threads (SLAM, net, loops, zenoh's, torch's) and their arenas exist
    tuned = tune_malloc(
        mc.malloc_arena_max, mc.malloc_mmap_threshold_kb, mc.malloc_trim_threshold_kb
    )
    if tuned:
        log.info("agent %d: glibc mallopt %s", ag.agent_id, tuned)
    if not mc.numpy_hugepages:  # true: numpy's own setting (its default, NUMPY_MADVISE_HUGEPAGE)
        numpy_hugepages(False)
    setup_torch(cfg.mapping.threads)
    pose_source = make_pose_source(cfg, sequence.intrinsics, gt_poses=False)
    pipeline = Pipeline.from_config(cfg, sequence.intrinsics, pose_source)
    descriptor = descriptors.default_model()
    intr = sequence.intrinsics
    fusion = None
    if cfg.fusion.enabled:
        from mcnd.collab.fusion import Fusion

        fusion = Fusion.from_config(
            cfg,
            intr,
            device=pipeline.chain.device,
            seed=ag.agent_id,
        )
    with session_from_config(net) as transport:
        links = Links(
            transport,
            ag.agent_id,
            net.budget_Bps,
            net.burst_bytes,
            overrides=overrides,
            chunk_bytes=net.chunk_bytes,
        )
        daemon = Daemon(
            agent=ag.agent_id,
            swarm=net.swarm,
            transport=transport,
            links=links,
            pipeline=pipeline,
            sequence=sequence,
            describe=descriptor.describe,
            descriptor_method=descriptor.name,
            delta_encoder=lambda: DeltaEncoder(
                mode=ag.delta_mode,
                skip_below=fc.send_min_change,
                outside_below=fc.send_min_change_outside,
                full_step=0.0 if fc.send_full_fp32 else fc.send_full_step,
                always_full=fc.send_full_fp32,
            ),
            run_dir=run_dir,
            preset=cfg.preset,
            linger_s=ag.linger_s,
            linger_wait_s=ag.linger_wait_s,
            weights_period_s=ag.weights_period_s,
            pose_period_s=ag.pose_period_s,
            report_period_s=net.report_period_s,
            stats_period_s=net.stats_period_s,
            query_timeout_s=ag.query_timeout_s,
            wait_peers=ag.wait_peers,
            wait_peers_s=ag.wait_peers_s,
            stop_grace_s=ag.stop_grace_s,
            fps=ag.fps,
            check_features=lambda f: extract_features(f.rgb, f.depth, intr),
            loop_period_s=ag.loop_period_s,
            fusion=fusion,
            refine_rays=ag.loop_refine_rays,
            refine_at=ag.loop_refine_at,
            inbox_peer_mb=net.inbox_peer_mb,
            inbox_total_mb=net.inbox_total_mb,
            stage_two=StageTwoParams(
                sigma_odom_m=ag.stage_two_odom_m,
                sigma_odom_max_m=ag.stage_two_odom_max_m,
                sigma_anchor_m=ag.stage_two_anchor_m,
            )
            if ag.stage_two
            else None,
            global_mesh_voxel_m=cfg.fusion.global_mesh_voxel_m if cfg.fusion.global_mesh else 0.0,
            global_mesh_keep_m=fc.global_mesh_keep_m,
            global_mesh_peer_views=fc.global_mesh_peer_views,
            global_mesh_peer_step=fc.global_mesh_peer_step,
            global_mesh_carve_m=fc.global_mesh_carve_m,
            view=_open_view(view, ag.agent_id, net.swarm),
            resume_every_s=ag.resume_every_s,
            resume_max_share=ag.resume_max_share,
            pull_schedule=None
            if fc.send_full_fp32
            else lambda: PullSchedule(
                ag.weights_period_s, fc.pull_max_period_s, fc.agree_cm, fc.pull_small_bytes
            ),
            weights_budget=lambda: WeightsBudget(
                0 if fc.send_full_fp32 else int(fc.weights_budget_kb * 1000),
                0.0 if fc.send_full_fp32 else fc.send_min_overlap_change,
                fc.weights_skip_slack,
            ),
        )
        daemon.loops = LoopManager(
            ag.agent_id,
            intr,
            daemon.own_pose,
            LoopParams(retry_s=ag.loop_retry_s, max_checks=ag.loop_max_checks),
            daemon.elapsed,
            seed=ag.agent_id,
            progress=lambda: daemon.progress.frame / max(daemon.progress.n_frames, 1),
            features_of=daemon.own_check_features,
        )
        if resume:
            daemon.restore(load_resume(daemon.resume.path, ag.agent_id, len(sequence)))
        else:  # a fresh run: never resume into an earlier run's state later
            for name in ("state.pt", "issued.json"):
                (daemon.resume_dir / name).unlink(missing_ok=True)

        def on_signal(signum, _frame):
            log.info("agent %d: signal %d, stopping", ag.agent_id, signum)
            daemon.links.stopping()  # what is in flight now is lost at the stop, not mid-run
            daemon.stop.set()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            return daemon.run()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
