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
        assert rec.pose_version_at_leave == 5  # what was held of the old one when it left
        process(9, 50.0, 2)  # an older process's hello replayed: not a restart
        assert rec.restarts == 1 and rec.hello["pid"] == 11
    finally:
        d.finished.set()
        links.close()


def test_peer_descriptors_are_held_once(tmp_path):
    """A peer's keyframe descriptors are held once: by the loop manager when it takes them
    (rows of one array a peer, copied in: PeerDescriptors), the record keeps none; else
    (no loop manager) by the record, in the same kind of table."""
    from types import SimpleNamespace

    from mcnd.net.links import Links
    from mcnd.net.memory import MemoryBus, MemoryTransport
    from protocol import encode
    from protocol.messages import KeyframeDescriptors

    got = {}
    loops = SimpleNamespace(add_peer_keyframes=lambda peer, descs, poses: got.update(descs))
    t = MemoryTransport(MemoryBus(), "a")
    d = Daemon(
        agent=1, swarm="default", transport=t, links=Links(t, 1, float("inf"), 1e6),
        pipeline=None, sequence=[], describe=None, descriptor_method="m",
        delta_encoder=None, run_dir=tmp_path, loops=loops,
    )  # fmt: skip
    desc = np.arange(3 * 8, dtype=np.uint8).reshape(3, 8)
    poses = np.repeat(np.eye(4)[None], 3, 0)
    msg = KeyframeDescriptors(kf_ids=np.array([4, 5, 6]), frame_indices=np.array([0, 3, 6]),
                              timestamps=np.zeros(3), descriptors=desc, poses=poses, method="m")  # fmt: skip
    try:
        d._on_message(2, "desc", encode(msg, src=2, seq=1))
        rec = d.records[2]
        assert sorted(got) == [4, 5, 6] and rec.kf_desc is None
        for j, k in enumerate([4, 5, 6]):
            assert np.array_equal(got[k], desc[j])
        assert rec.to_json()["keyframes"] == 3 and rec.to_json()["descriptor_bytes"] == 8
        d.loops = None  # nobody searches them: the record's table
        d._on_message(3, "desc", encode(msg, src=3, seq=1))
        ids, rows = d.records[3].kf_desc.stacked()
        assert ids.tolist() == [4, 5, 6] and np.array_equal(rows, desc)
    finally:
        t.close()


def test_pose_updates_write_the_sent_poses_in_place(tmp_path):
    """A moved keyframe's pose as sent is written into its array (not a new array an update:
    small long-lived allocations made among a frame's temporaries pin their pages)."""
    from types import SimpleNamespace

    d = _daemon(tmp_path)
    d.resume.every_s = 0  # no issued.json
    moved = np.eye(4)
    moved[0, 3] = 0.5
    d.pipeline = SimpleNamespace(keyframe_poses=lambda: {0: np.eye(4), 1: moved})
    d.sent_poses = {0: np.eye(4), 1: np.eye(4)}
    before = dict(d.sent_poses)
    d._send_pose_updates(force=True)
    assert d.pose_version == 1 and d.sent_poses[1] is before[1] and d.sent_poses[0] is before[0]
    assert np.array_equal(d.sent_poses[1], moved) and np.array_equal(d.own_pose(1), moved)
