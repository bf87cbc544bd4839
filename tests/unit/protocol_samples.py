"""One deterministic instance of every protocol message (shared by the protocol tests)."""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.messages import (
    AlignmentResult,
    ChannelCount,
    CheckPacket,
    DeltaEntry,
    FrameAnnouncement,
    Hello,
    KeyframeDescriptors,
    LinkStats,
    LoopAck,
    LoopRequest,
    PeerLink,
    PoseUpdates,
    SlamOver,
    WeightsDelta,
    WeightsFull,
)


def _poses(n: int, seed: int) -> np.ndarray:
    """n rigid poses from integer quaternions and translations: only +, *, / and sqrt
    (correctly rounded everywhere), so every machine builds the same bits (a LAPACK QR
    differed by an ulp between CPUs and broke the golden frames)."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        w, x, y, z = rng.integers(-1000, 1001, 4).astype(np.float64)
        s = np.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / s, x / s, y / s, z / s
        out[i, :3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        out[i, :3, 3] = rng.integers(-4096, 4097, 3) / 1024.0
    return out


def sample_messages() -> dict[str, object]:
    rng = np.random.default_rng(0)
    n = 3
    return {
        "hello": Hello(
            agent=1,
            swarm="default",
            host="robot1",
            pid=4242,
            started_unix=1.75e9,
            preset="cpu",
            map_version=7,
            n_keyframes=12,
            budget_Bps=250000.0,
            software="mcnd 0.1.0",
        ),
        "slam_over": SlamOver(weights_version=25, pose_version=41, done=True),
        "kf_desc": KeyframeDescriptors(
            kf_ids=np.arange(n, dtype=np.int64),
            frame_indices=np.array([0, 9, 17], dtype=np.int64),
            timestamps=np.array([0.0, 0.3, 0.5667]),
            descriptors=rng.integers(0, 256, (n, 512), dtype=np.uint8),
            poses=_poses(n, 1),
            method="test-desc",
        ),
        "pose_upd": PoseUpdates(
            version=4,
            kf_ids=np.array([0, 2], dtype=np.int64),
            poses=np.array(
                [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0], [1.0, -1.0, 0.5, 0.6, 0.0, 0.0, 0.8]],
                dtype=np.float32,
            ),
        ),
        "loop_req": LoopRequest(request_id=5, query_kf=11, target_kf=3, score=0.83),
        "check_pkt": CheckPacket(
            request_id=5,
            kf_id=3,
            width=640,
            height=480,
            intrinsics=np.array([600.0, 600.0, 319.5, 239.5]),
            pose=_poses(1, 2)[0],
            keypoints=rng.uniform(0, 480, (16, 2)).astype(np.float16),
            points=np.concatenate(
                [rng.integers(-2000, 2000, (16, 2)), rng.integers(300, 4000, (16, 1))], axis=1
            ).astype(np.int16),
            features=rng.integers(0, 256, (16, 64), dtype=np.uint8),
            cloud=rng.integers(-2000, 2000, (8, 3)).astype(np.int16),
            normals=np.tile(np.array([0, 0, -127], np.int8), (8, 1)),
        ),
        "align_res": AlignmentResult(
            request_id=5,
            src_kf=11,
            dst_kf=3,
            transform=_poses(1, 3)[0],
            matches=150,
            inliers=120,
            rmse_m=0.012,
            icp_rmse_m=0.004,
            icp_fitness=0.3,
            accepted=True,
            reason="",
        ),
        "loop_ack": LoopAck(request_id=5, kind="align_res"),
        "frame_ann": FrameAnnouncement(
            version=3,
            root=1,
            component=[1, 2, 4],
            transform=_poses(1, 4)[0],
            edge_agents=np.array([[1, 2], [2, 4]], dtype=np.int64),
            edge_kfs=np.array([[3, 11], [7, 0]], dtype=np.int64),
            edge_T=_poses(2, 5),
            edge_inliers=np.array([40, 33], dtype=np.int64),
            edge_rmse=np.array([0.004, 0.006], dtype=np.float32),
        ),
        "weights_full": WeightsFull(
            version=1,
            tensors={
                "grid": rng.normal(0, 1e-2, (64, 2)).astype(np.float32),
                "mlp.w": rng.normal(0, 0.3, (4, 8)).astype(np.float32),
                "beta": np.array(0.1, dtype=np.float32),
            },
        ),
        "weights_delta": WeightsDelta(
            base_version=1,
            version=2,
            block=4,
            entries=[
                DeltaEntry(
                    name="grid",
                    shape=[64, 2],
                    row_len=2,
                    rows_kind="index",
                    rows=np.array([3, 10], dtype=np.uint32),
                    scales=np.array([0.01], dtype=np.float32),
                    values=np.array([127, -3, 0, 64], dtype=np.int8),
                ),
                DeltaEntry(
                    name="mlp.w",
                    shape=[4, 8],
                    row_len=8,
                    rows_kind="mask",
                    rows=np.packbits(np.array([0, 1, 0, 0], dtype=np.uint8)),
                    scales=np.array([0.5, 0.25], dtype=np.float32),
                    values=np.array([1, 2, 3, 4, 5, 6, 7, -8], dtype=np.int8),
                ),
            ],
        ),
        "link_stats": LinkStats(
            agent=1,
            t_s=12.5,
            links=[
                PeerLink(
                    peer=2,
                    budget_Bps=100000.0,
                    burst_bytes=64000.0,
                    sent_bytes=123456,
                    recv_bytes=65432,
                    deferred_bytes=1000,
                    dropped_msgs=0,
                    channels=[
                        ChannelCount("desc", 4000, 10, 3900, 9),
                        ChannelCount("pose", 800, 10, 780, 10),
                    ],
                )
            ],
            state="running",
            frame=42,
            n_frames=300,
            keyframes=9,
            fps=3.5,
            tracking="ok",
            component=[1, 2],
        ),
    }


def assert_same(a, b):
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, dict):
            assert list(x) == list(y)
            for k in x:
                assert x[k].dtype == y[k].dtype
                np.testing.assert_array_equal(x[k], y[k])
        elif isinstance(x, list) and x and dataclasses.is_dataclass(x[0]):
            assert len(x) == len(y)
            for u, v in zip(x, y, strict=True):
                assert_same(u, v)
        else:
            assert x == y
