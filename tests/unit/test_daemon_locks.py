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
