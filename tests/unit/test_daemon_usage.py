"""status.json reports the daemon's CPU seconds, peak RSS, RSS after its last heap trim and
SLAM wall time (bench/scaling, bench/soak)."""

from __future__ import annotations

import time

import numpy as np

from mcnd.agent.daemon import Daemon


def test_usage_counts_cpu_rss_and_the_slam_time(tmp_path):
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=None, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
    )  # fmt: skip
    u = d._usage()
    assert u["cpu_s"] > 0 and u["max_rss_mb"] > 10 and u["slam_s"] is None
    assert u["rss_trimmed_mb"] is None  # no trim yet
    d._trim_heap()
    assert 10 < d._usage()["rss_trimmed_mb"] <= d._usage()["max_rss_mb"]
    c0 = u["cpu_s"]
    sum(i * i for i in range(2_000_000))  # some CPU
    assert d._usage()["cpu_s"] > c0
    now = time.monotonic()
    d._slam_started = now - 5.0
    assert d._usage()["slam_s"] >= 5.0  # running: up to now
    d._slam_ended = now - 2.0
    assert d._usage()["slam_s"] == 3.0  # done: to the last frame


def test_rss_trimmed_is_the_latest_trim_and_slam_steps_trim_themselves(tmp_path):
    """While SLAM steps, the report loop leaves trimming to the loop's own trims (every
    heap_trim_every frames): status.json's rss_trimmed_mb is the newer of the two."""
    from types import SimpleNamespace

    pipe = SimpleNamespace(last_trim=None)
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=pipe, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path,
    )  # fmt: skip
    assert d.rss_trimmed_mb is None and not d._slam_stepping()
    d._trim_heap()
    own = d.rss_trimmed_mb
    assert own > 10
    pipe.last_trim = (time.monotonic(), 12345.0)  # the SLAM loop trimmed later
    assert d.rss_trimmed_mb == 12345.0
    d._trim_heap()  # and now the daemon again
    assert d.rss_trimmed_mb != 12345.0
    d._slam_started = time.monotonic()
    assert d._slam_stepping()
    d._slam_ended = time.monotonic()
    assert not d._slam_stepping()
    assert d.data_at_trim() == {}  # a pipeline that reports no data
    pipe.last_trim_data = {"data": {"keyframes": 2_000_000, "map": 500_000}, "malloc_used": 9e7}
    pipe.last_trim = (time.monotonic(), 1.0)
    u = d._usage()
    assert u["rss_trimmed_mb"] == 1.0 and u["data_mb"] == 2.5 and u["malloc_used_mb"] == 90.0
    assert u["data_by_kind_mb"] == {"keyframes": 2.0, "map": 0.5}
    assert "rss_anon_trimmed_mb" not in u  # a pipeline that reports no anonymous RSS
    pipe.last_trim_data["rss_anon"] = 123.44
    assert d._usage()["rss_anon_trimmed_mb"] == 123.4
    d.snapshot = (3, {"submap0.a": np.zeros(250_000, np.float32)})  # weights served to peers
    u = d._usage()
    assert u["data_by_kind_mb"] == {"keyframes": 2.0, "map": 0.5, "served_weights": 1.0}
    assert u["data_mb"] == 3.5


def test_data_count_the_peers_fields_mirrors_and_the_fusion_optimiser_each_buffer_once(tmp_path):
    """status.json's data hold what the daemon keeps of its peers by design (a soak agent's
    first distillation round: +28 MB of heap in use that the data did not explain)."""
    from types import SimpleNamespace

    import torch

    from mcnd.agent.daemon import PeerRecord
    from mcnd.collab.fusion import Fusion
    from protocol.deltas import DeltaEncoder, WeightsState

    pipe = SimpleNamespace(
        last_trim=(time.monotonic(), 1.0), last_trim_data={"data": {"map": 0}, "malloc_used": 0}
    )
    fu = Fusion(lambda: None, np.eye(3), 4, 4, 0.1, 5.0)
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=pipe, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path, fusion=fu,
    )  # fmt: skip
    assert d._usage()["data_by_kind_mb"] == {"map": 0.0}  # nothing of any peer's yet
    peer = np.zeros(500_000, np.float32)  # 2 MB, received from agent 2
    d.records[2] = PeerRecord(2, weights=WeightsState(4, {"a": peer, "b": peer[:10]}))
    enc = d.encoders[2] = DeltaEncoder()
    a, b = np.zeros(250_000, np.float32), np.ones(250_000, np.float32)  # 1 MB each
    enc.encode({"a": a, "b": b}, 1)
    enc.encode({"a": a + 1.0, "b": b}, 2)  # mirrors of versions 1 and 2 share b
    p = torch.zeros(125_000, requires_grad=True)  # 0.5 MB: Adam's two moments 1 MB
    opt = fu._optimizer(SimpleNamespace(fields=[SimpleNamespace(encoding_parameters=lambda: [p])]))
    p.grad = torch.ones_like(p)
    opt.step()
    kinds = d._usage()["data_by_kind_mb"]
    assert kinds == {"map": 0.0, "peer_weights": 2.0, "peer_mirrors": 3.0, "fusion_optimiser": 1.0}
    fu.drop_optimizer()  # after the last round
    assert "fusion_optimiser" not in d._usage()["data_by_kind_mb"]


def test_unique_bytes_counts_a_shared_buffer_once():
    import torch

    from mcnd.agent.memprobe import unique_bytes

    x = np.zeros(1000, np.float32)
    t = torch.from_numpy(x)
    assert unique_bytes([x, x[10:], x.reshape(10, 100), t]) == 4000
    seen: set = set()
    assert unique_bytes([x], seen) == 4000 and unique_bytes([t, np.ones(10)], seen) == 80
    assert unique_bytes([torch.zeros(3, dtype=torch.float64), "not an array"]) == 24


def test_data_count_what_the_loop_closure_holds(tmp_path):
    """The loop manager's own descriptors and check features, the peers' keyframe poses
    and, in a record, a peer's descriptors (where no loop manager takes them)."""
    from types import SimpleNamespace

    from mcnd.agent.daemon import PeerRecord
    from mcnd.collab.checkpacket import KeyframeFeatures
    from mcnd.collab.loops import LoopManager, LoopParams, PeerDescriptors
    from mcnd.types import Intrinsics

    intr = Intrinsics(160, 120, 100.0, 100.0, 80.0, 60.0)
    loops = LoopManager(1, intr, {0: np.eye(4)}.get, LoopParams(), lambda: 0.0)
    z = np.zeros
    feats = KeyframeFeatures(z((100, 2), np.float32), z((100, 3), np.float32),
                             z((100, 32), np.uint8), z((50, 3), np.float32), z((50, 3), np.float32))  # fmt: skip
    loops.add_own_keyframe(0, z(1000, np.float32), feats)  # 4000 + 800 + 1200 + 3200 + 600 + 600
    loops.set_peer_poses(2, {0: np.eye(4), 1: np.eye(4)})  # 2 x 128
    assert sum(a.nbytes for a in loops.held_arrays()) == 4000 + 6400 + 256
    pipe = SimpleNamespace(
        last_trim=(time.monotonic(), 1.0), last_trim_data={"data": {}, "malloc_used": 0}
    )
    d = Daemon(
        agent=1, swarm="default", transport=None, links=None, pipeline=pipe, sequence=[],
        describe=None, descriptor_method="", delta_encoder=None, run_dir=tmp_path, loops=loops,
    )  # fmt: skip
    assert d._usage()["data_by_kind_mb"] == {"loops": 0.011}  # 10,656 bytes
    desc = PeerDescriptors()
    desc.update({0: np.zeros(1000, np.float32)})  # rows reserved for 16: 64,000 + 128 ids
    d.records[3] = PeerRecord(3, kf_desc=desc, kf_poses={5: np.eye(4)})
    assert d._usage()["data_by_kind_mb"] == {"loops": 0.075}  # + 64,256
