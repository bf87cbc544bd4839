"""The daemon's lock order: the LoopManager calls Daemon.own_pose under its own lock, and
the daemon calls the LoopManager holding its own lock (status, received messages), so
own_pose must not wait on the daemon's lock (a deadlock froze a bench agent mid-run)."""

from __future__ import annotations

import threading

import numpy as np

from mcnd.agent.daemon import Daemon


def _daemon(tmp_path) -> Daemon:
    return Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=None, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
    )  # fmt: skip


def test_own_pose_does_not_wait_on_the_daemon_lock(tmp_path):
    d = _daemon(tmp_path)
    d.sent_poses[3] = np.eye(4)
    got = []
    with d.lock:  # another thread (the report thread's status_doc) holds it
        t = threading.Thread(target=lambda: got.append(d.own_pose(3)), daemon=True)
        t.start()
        t.join(timeout=10)
    assert not t.is_alive() and got and np.array_equal(got[0], np.eye(4))
    assert d.own_pose(4) is None


def test_a_restart_unseen_by_liveliness_is_told_by_the_hello(tmp_path):
    """Agent 2 comes back as a new process while zenoh still holds its old session's
    token (no leave, no join): its hello (another pid, started later) is taken as a leave
    and a join, so its messages, numbered from 1 again, are not replays, and its pose
    versions count afresh."""
    from mcnd.net.links import Links
    from mcnd.net.memory import MemoryBus, MemoryTransport
    from mcnd.net.peers import PeerEvent
    from protocol import encode
    from protocol.messages import Hello, PoseUpdates

    t = MemoryTransport(MemoryBus(), "a")
    links = Links(t, 1, float("inf"), 1e6)
    d = Daemon(
        agent=1, swarm="default", transport=t, links=links, pipeline=None, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
        weights_period_s=60.0,
    )  # fmt: skip

    def process(pid: int, started: float, pose_version: int) -> None:
        hello = Hello(agent=2, swarm="default", host="h", pid=pid, started_unix=started)
        d._on_message(2, "control", encode(hello, src=2, seq=1))
        upd = PoseUpdates(version=pose_version, kf_ids=np.array([0]), poses=np.eye(4)[None])
        d._on_message(2, "pose", encode(upd, src=2, seq=1))

    try:
        d._on_peer(PeerEvent(2, True))
        process(10, 100.0, 5)
        process(10, 100.0, 6)  # the same process repeating itself: replays, no restart
        rec = d.record(2)
        assert rec.restarts == 0 and rec.bad_msgs == 2 and rec.pose_version == 5
        process(11, 150.0, 1)  # the new process, numbering from 1
        assert rec.restarts == 1 and rec.joins == 2 and rec.leaves == 1
        assert rec.bad_msgs == 2 and rec.hello["pid"] == 11 and rec.pose_version == 1
        process(9, 50.0, 2)  # an older process's hello replayed: not a restart
        assert rec.restarts == 1 and rec.hello["pid"] == 11
    finally:
        d.finished.set()
        links.close()
