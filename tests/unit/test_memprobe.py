"""mcnd.agent.memprobe: the by-attribute memory table a soak daemon writes (#11)."""

from __future__ import annotations

import json
from array import array
from types import SimpleNamespace

import numpy as np

from mcnd.agent.memprobe import MemoryProbe, attribute_table, growth, held_bytes


def test_held_bytes_counts_each_buffer_once_and_python_objects_with_py():
    a = np.zeros(1000, np.float64)
    root = {"x": a, "y": a[10:], "z": [a]}
    assert held_bytes(root) == 8000  # a view and a second reference: the base once
    series = [[float(i), i * 1000] for i in range(1000)]  # a links' send series: no arrays
    assert held_bytes(series) == 0
    assert held_bytes(series, py=True) > 1000 * 56  # a list and a float each, at least


def test_held_bytes_counts_a_buffer_an_array_and_a_tensor_share_once():
    import torch

    a = np.zeros(1000, np.float32)
    t = torch.from_numpy(a)  # a peer's chain built on its received weights (fusion)
    assert held_bytes({"weights": a, "chain": [t], "ref": (t.detach(),)}) == 4000
    assert held_bytes({"weights": a, "chain": [t.clone()]}) == 8000  # a copy: twice
    assert held_bytes([np.zeros(0), torch.zeros(0), np.zeros(3)]) == 24


def test_the_gc_walks_keep_the_other_threads_out(monkeypatch):
    """gc.get_objects() hands out tuples another thread is still building; a thread switch
    while its list is alive made that thread fail (SystemError in tupleobject.c, a soak
    daemon's SLAM and net threads during a memory sample). The walks run with no switch."""
    import gc
    import sys

    from mcnd.agent import memprobe

    seen, real = [], gc.get_objects
    monkeypatch.setattr(
        memprobe.gc, "get_objects", lambda *a: seen.append(sys.getswitchinterval()) or real(*a)
    )
    before = sys.getswitchinterval()
    assert memprobe.py_objects() > 1000 and memprobe.torch_live_mb() >= 0

    class Marker:  # noqa: B903
        pass

    keep = [Marker() for _ in range(250)]
    types = memprobe.py_types()
    assert types[f"{__name__}.{Marker.__qualname__}"] == len(keep) and min(types.values()) >= 200
    assert len(seen) == 3 and min(seen) >= 50 * before and min(seen) >= 1.0
    assert sys.getswitchinterval() == before


def _daemon(n_peers: int, n_poses: int):
    recs = {
        p: SimpleNamespace(kf_poses={k: np.eye(4) for k in range(n_poses)}, msgs={"hello": 1})
        for p in range(2, 2 + n_peers)
    }
    loops = SimpleNamespace(_served={(2, k): SimpleNamespace(pts=np.zeros(500)) for k in range(3)})
    pipe = SimpleNamespace(pose_source=SimpleNamespace(kfs=[np.zeros(100)]), chain=np.zeros(10))
    return SimpleNamespace(pipeline=pipe, records=recs, loops=loops, my_kfs={0: 1}, other=b"ab")


def test_attribute_table_splits_the_collaboration_state_per_attribute():
    d = _daemon(3, 10)
    t = attribute_table(d, split=("records", "loops"))
    assert t["tracker.kfs"] == 800 and t["pipeline.chain"] == 80 and t["daemon.other"] == 2
    assert t["daemon.records[*].kf_poses"] == 3 * 10 * 16 * 8  # summed over the peers
    assert t["daemon.loops._served[*].pts"] == 3 * 500 * 8
    assert "daemon.records" not in t and "daemon.loops" not in t


def test_the_probe_writes_samples_and_growth_ranks_what_grew(tmp_path):
    probe = MemoryProbe.from_env(tmp_path, {"MCND_MEMORY_EVERY": "50"})
    assert MemoryProbe.from_env(tmp_path, {}) is None
    assert not probe.due(49) and probe.due(50)
    for frame, n_poses in ((50, 100), (100, 100), (200, 600)):
        probe.sample(_daemon(2, n_poses), frame, 1.0)
    assert not probe.due(200) and probe.due(250)
    samples = [json.loads(s) for s in (tmp_path / "memory.jsonl").read_text().splitlines()]
    assert [s["frame"] for s in samples] == [50, 100, 200]
    assert samples[0]["pymalloc_arenas"] > 0 and 0 < samples[0]["pymalloc_used_mb"] < 1e4
    rows = growth(samples, from_frame=100)
    name, mb_per_100, now = rows[0]
    assert name == "daemon.records[*].kf_poses"
    # 2 peers x 500 more 4x4 float64 poses, 128 B each plus its array and key objects
    assert now >= 2 * 600 * 128 and 2 * 500 * 128 / 1e6 <= mb_per_100 <= 2 * 500 * 400 / 1e6


def test_data_bytes_by_kind_counts_the_pipelines_data():
    """memprobe.data_bytes: the store's rows, the map, the Adam moments, the tracker, the
    records (length x the last one), of the pipeline's own objects only."""
    from types import SimpleNamespace as N

    import numpy as np
    import torch

    from mcnd.agent.memprobe import data_bytes

    class Store:
        def nbytes(self):
            return 1000

    w = torch.zeros(100)  # the own field's parameter, 400 B
    opt = N(state={w: {"exp_avg": torch.zeros(100), "exp_avg_sq": torch.zeros(100)}})
    kf = N(nbytes=lambda: 300)
    edge = N(nbytes=lambda: 10 * 2 * 4 + 10 * 4)  # an edge in memory: target, weight
    tracker = N(kfs=[kf, kf], edges={(0, 1): edge}, G=torch.zeros(2, 4, 4, dtype=torch.float64),
                z=None, frames=[(0, np.eye(4))] * 5, states=[], _kf_frame=[])  # fmt: skip
    pipe = N(store=Store(), map_bytes=lambda: 400, mapper=N(_opts={0: opt}, _beta_opt=None),
             chain=N(w=w), pose_source=tracker, steps=[], _stamps=array("d", [0.5] * 3), kf_log=[],
             _kf_stamps={})  # fmt: skip
    got = data_bytes(pipe)
    assert got["keyframes"] == 1000 and got["map"] == 400 and got["optimiser"] == 800
    assert got["tracker"] == 2 * 300 + 10 * 2 * 4 + 10 * 4 + 2 * 16 * 8
    assert got["records"] > 5 * 128 + 3 * 24  # the trajectory's poses and the stamps
    assert got.keys() == {"keyframes", "map", "optimiser", "tracker", "records"}


def _free_elsewhere(lock) -> bool:
    """Could another thread take `lock` now (is it free of this one)?"""
    import threading

    got = []

    def probe():
        ok = lock.acquire(blocking=False)
        got.append(ok)
        if ok:
            lock.release()

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return got[0]


class _Spy(list):
    """A list that notes, each time a walk reads it, which of `locks` were held then."""

    def __init__(self, items, locks):
        super().__init__(items)
        self.locks, self.reads = locks, []

    def __iter__(self):
        self.reads.append([not _free_elsewhere(lk) for lk in self.locks])
        return super().__iter__()


def test_the_walk_reads_other_threads_objects_under_their_locks():
    """memory.jsonl's walk runs in the SLAM thread while the net and loop threads change the
    daemon's collaboration state (a crash was blamed on such a race): the daemon's
    attributes are read under the daemon's lock, an object with its own lock (the loop
    manager's) under that one too."""
    import threading

    d = _daemon(1, 2)
    d.lock, d.loops.lock = threading.RLock(), threading.RLock()
    d.sent = _Spy([np.zeros(10)], [d.lock, d.loops.lock])
    d.loops._peer_desc = _Spy([np.zeros(20)], [d.lock, d.loops.lock])
    d.pipeline.chain = _Spy([np.zeros(5)], [d.lock])
    t = attribute_table(d, split=("loops",))
    assert t["daemon.sent"] == 80 and t["daemon.loops._peer_desc"] == 160
    assert d.sent.reads == [[True, False]]  # the daemon's lock
    assert d.loops._peer_desc.reads == [[True, True]]  # and the loop manager's
    assert d.pipeline.chain.reads == [[False]]  # the SLAM thread's own: no lock
    assert _free_elsewhere(d.lock) and _free_elsewhere(d.loops.lock)  # all released


def test_the_walk_leaves_out_what_it_cannot_lock_in_time(monkeypatch):
    """An object whose lock another thread keeps is left out (named in skips), not waited on."""
    import threading

    from mcnd.agent import memprobe

    monkeypatch.setattr(memprobe, "GUARD_TIMEOUT_S", 0.05)
    busy = SimpleNamespace(_cond=threading.Condition(), data=np.zeros(100))
    root = {"busy": busy, "free": np.zeros(10)}
    taken, done = threading.Event(), threading.Event()

    def keep():
        with busy._cond:
            taken.set()
            done.wait(5)

    th = threading.Thread(target=keep)
    th.start()
    taken.wait(5)
    skips: list = []
    try:
        assert held_bytes(root, skips=skips) == 80 and skips == ["SimpleNamespace"]
    finally:
        done.set()
        th.join()
    assert held_bytes(root) == 880  # free again: counted


def test_the_walk_does_not_wait_on_the_locks_it_holds(monkeypatch):
    """Locks, conditions and events are not walked (no data): a Condition's own _lock is
    the lock its owner's walk holds (a first version waited 2 s on each, twice a sample)."""
    import threading

    from mcnd.agent import memprobe

    monkeypatch.setattr(memprobe, "GUARD_TIMEOUT_S", 0.05)
    ev = threading.Event()
    o = SimpleNamespace(_cond=threading.Condition(threading.Lock()), stop=ev, data=np.zeros(10))
    skips: list = []
    assert held_bytes({"o": o, "e": ev, "l": threading.Lock()}, skips=skips) == 80
    assert skips == []
