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
    seen: set[int] = set()
    assert unique_bytes([x], seen) == 4000 and unique_bytes([t, np.ones(10)], seen) == 80
    assert unique_bytes([torch.zeros(3, dtype=torch.float64), "not an array"]) == 24
