import dataclasses

import msgpack
import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from protocol_samples import _poses, assert_same, sample_messages

from protocol import SCHEMA_VERSION, ProtocolError, decode, encode
from protocol.codec import CHANNEL_MAX_BYTES, ZSTD_LEVEL, unpack_frame
from protocol.messages import MESSAGE_TYPES, Channel, PoseUpdates, pose_to_vec7, vec7_to_pose

SAMPLES = sample_messages()


def test_every_message_type_has_a_sample():
    assert set(SAMPLES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    msg = SAMPLES[name]
    data = encode(msg, src=3, seq=99)
    env = decode(data, max_bytes=CHANNEL_MAX_BYTES[msg.CHANNEL], channel=msg.CHANNEL)
    assert (env.src, env.seq) == (3, 99)
    assert_same(env.msg, msg)
    assert encode(env.msg, 3, 99) == data  # deterministic


def test_big_endian_and_strided_arrays_travel_as_little_endian():
    m = SAMPLES["kf_desc"]
    m2 = dataclasses.replace(m, timestamps=m.timestamps.astype(">f8"), poses=m.poses[:, :, :])
    m2.descriptors = np.asfortranarray(m.descriptors)
    assert encode(m2, 1, 1) == encode(m, 1, 1)


def test_wrong_channel_rejected():
    data = encode(SAMPLES["hello"], 1, 1)
    with pytest.raises(ProtocolError, match="channel"):
        decode(data, channel=Channel.DESC)


def _frame(obj) -> bytes:
    raw = msgpack.packb(obj, use_bin_type=True)
    return zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_content_size=True).compress(raw)


def _obj(name="kf_desc"):
    return unpack_frame(encode(SAMPLES[name], 1, 2))


def test_wrong_version_rejected():
    o = _obj()
    o["v"] = SCHEMA_VERSION - 1  # the previous schema (v1: loop messages without ICP data)
    with pytest.raises(ProtocolError, match="version"):
        decode(_frame(o))


def test_unknown_type_and_missing_or_extra_fields_rejected():
    o = _obj()
    o["t"] = "nope"
    with pytest.raises(ProtocolError, match="type"):
        decode(_frame(o))
    o = _obj()
    del o["body"]["method"]
    with pytest.raises(ProtocolError, match="fields"):
        decode(_frame(o))
    o = _obj()
    o["body"]["extra"] = 1
    with pytest.raises(ProtocolError, match="fields"):
        decode(_frame(o))


@pytest.mark.parametrize("dtype", ["float64", "complex64", "object", "<U4", "bool"])
def test_wrong_dtype_rejected(dtype):
    o = _obj()
    a = o["body"]["descriptors"]
    a["dtype"] = dtype
    a["shape"] = [3, 512 // np.dtype("float64").itemsize] if dtype == "float64" else a["shape"]
    with pytest.raises(ProtocolError, match="dtype"):
        decode(_frame(o))


def test_shape_mismatches_rejected():
    o = _obj()
    o["body"]["descriptors"]["shape"] = [3, 511]  # does not match the byte length
    with pytest.raises(ProtocolError, match="bytes"):
        decode(_frame(o))
    o = _obj()
    o["body"]["kf_ids"] = {"dtype": "int64", "shape": [2], "bytes": bytes(16)}  # N=2 vs 3
    with pytest.raises(ProtocolError, match="does not fit"):
        decode(_frame(o))
    o = _obj()
    d = np.zeros((3, 2048), np.uint8)  # 2 KB descriptor rows
    o["body"]["descriptors"] = {"dtype": "uint8", "shape": [3, 2048], "bytes": d.tobytes()}
    with pytest.raises(ProtocolError):
        decode(_frame(o))
    o = _obj()
    o["body"]["descriptors"]["shape"] = [1 << 40, 0]
    with pytest.raises(ProtocolError):
        decode(_frame(o))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rejected(bad):
    m = SAMPLES["pose_upd"]
    p = m.poses.copy()
    p[1, 2] = bad
    with pytest.raises(ProtocolError, match="non-finite"):
        encode(PoseUpdates(version=1, kf_ids=m.kf_ids, poses=p), 1, 1)
    o = _obj("pose_upd")
    o["body"]["poses"]["bytes"] = p.tobytes()
    with pytest.raises(ProtocolError, match="non-finite"):
        decode(_frame(o))
    o = _obj("loop_req")
    o["body"]["score"] = float(bad)
    with pytest.raises(ProtocolError, match="finite"):
        decode(_frame(o))


def test_non_rigid_pose_rejected():
    o = _obj()
    p = SAMPLES["kf_desc"].poses.copy()
    p[0, :3, :3] *= 2
    o["body"]["poses"]["bytes"] = p.tobytes()
    with pytest.raises(ProtocolError, match="orthonormal"):
        decode(_frame(o))


def test_size_limits_checked_before_decompression():
    data = encode(SAMPLES["weights_full"], 1, 1)
    with pytest.raises(ProtocolError, match="exceeds"):
        decode(data, max_bytes=len(data) - 1)
    # a zip bomb: tiny frame declaring 64 MiB of content
    bomb = zstandard.ZstdCompressor(level=19, write_content_size=True).compress(bytes(64 << 20))
    assert len(bomb) < 1 << 16
    with pytest.raises(ProtocolError, match="content"):
        decode(bomb, max_bytes=1 << 20)
    # no declared content size: rejected outright
    cobj = zstandard.ZstdCompressor(write_content_size=False).compressobj()
    unsized = cobj.compress(msgpack.packb(_obj())) + cobj.flush()
    with pytest.raises(ProtocolError, match="content size"):
        decode(unsized)


def test_trailing_and_truncated_frames_rejected():
    data = encode(SAMPLES["hello"], 1, 1)
    for bad in (data + b"\x00", data + data, data[:-1], data[: len(data) // 2], b"", b"\x28\xb5"):
        with pytest.raises(ProtocolError):
            decode(bad)


def test_non_msgpack_and_ext_types_rejected():
    with pytest.raises(ProtocolError):
        decode(zstandard.ZstdCompressor(write_content_size=True).compress(b"\xc1\xc1"))
    ext = msgpack.packb(msgpack.ExtType(1, b"x"))
    with pytest.raises(ProtocolError):
        decode(zstandard.ZstdCompressor(write_content_size=True).compress(ext))
    with pytest.raises(ProtocolError):
        decode("not bytes")  # type: ignore[arg-type]


def test_bad_envelope_scalars_rejected():
    for key, value in (("src", -1), ("seq", "1"), ("src", True), ("seq", 1 << 63)):
        o = _obj("hello")
        o[key] = value
        with pytest.raises(ProtocolError):
            decode(_frame(o))


def test_delta_entry_consistency_rejected():
    o = _obj("weights_delta")
    o["body"]["entries"][0]["rows"] = {
        "dtype": "uint32",
        "shape": [2],
        "bytes": np.array([10, 3], "<u4").tobytes(),
    }
    with pytest.raises(ProtocolError, match="unsorted"):
        decode(_frame(o))
    o = _obj("weights_delta")
    o["body"]["entries"][0]["rows"] = {
        "dtype": "uint32",
        "shape": [2],
        "bytes": np.array([3, 64], "<u4").tobytes(),
    }
    with pytest.raises(ProtocolError, match="range"):
        decode(_frame(o))
    o = _obj("weights_delta")
    o["body"]["entries"][1]["rows_kind"] = "all"
    with pytest.raises(ProtocolError):
        decode(_frame(o))
    for shape in ([2**31] * 4, [2**31, 2**31, 2**31, 2]):  # products beyond int64
        o = _obj("weights_delta")
        o["body"]["entries"][1]["shape"] = shape
        with pytest.raises(ProtocolError):
            decode(_frame(o))


def test_unknown_channel_argument_rejected():
    with pytest.raises(ProtocolError, match="channel"):
        decode(encode(SAMPLES["hello"], 1, 1), channel="bogus")


def test_pose_vec7_round_trip():
    T = _poses(50, 7)
    T[0, :3, :3] = np.diag([1.0, -1.0, -1.0])  # 180 degree rotation (w = 0)
    np.testing.assert_allclose(vec7_to_pose(pose_to_vec7(T)), T, atol=1e-9)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=4096))
def test_random_bytes_never_crash(data):
    with pytest.raises(ProtocolError):
        decode(data)


_ENCODED = {k: encode(m, 1, 1) for k, m in SAMPLES.items()}


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(_ENCODED)), st.data())
def test_mutated_frames_never_crash(name, data):
    frame = bytearray(_ENCODED[name])
    raw = bytearray(
        unpack_frame(bytes(frame)) and zstandard.ZstdDecompressor().decompress(bytes(frame))
    )
    # flip bytes of the msgpack content (recompressed so zstd accepts it) or of the frame itself
    target = data.draw(st.sampled_from(["raw", "frame"]))
    buf = raw if target == "raw" else frame
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    buf = buf[:cut] if data.draw(st.booleans()) else buf
    blob = (
        zstandard.ZstdCompressor(write_content_size=True).compress(bytes(buf))
        if target == "raw"
        else bytes(buf)
    )
    try:
        env = decode(blob)
    except ProtocolError:
        return
    assert type(env.msg).TYPE in MESSAGE_TYPES  # survived mutation: still a valid message


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 40),
    st.sampled_from(["uint8", "float16"]),
    st.integers(1, 64),
    st.sampled_from([(np.float64, False), (np.float32, True), (np.float64, True)]),
    st.integers(0, 2**31 - 1),
)
def test_random_valid_messages_round_trip(n, ddtype, d, pose_kind, seed):
    from protocol.messages import KeyframeDescriptors

    rng = np.random.default_rng(seed)
    dtype, vec7 = pose_kind
    T = _poses(n, seed)
    msg = KeyframeDescriptors(
        kf_ids=rng.integers(0, 1 << 40, n),
        frame_indices=rng.integers(0, 1 << 20, n),
        timestamps=rng.uniform(0, 1e4, n),
        descriptors=(
            rng.integers(0, 256, (n, d)).astype(np.uint8)
            if ddtype == "uint8"
            else rng.normal(size=(n, d)).astype(np.float16)
        ),
        poses=(pose_to_vec7(T) if vec7 else T).astype(dtype),
        method="m" * (seed % 50),
    )
    env = decode(encode(msg, seed, n), channel="desc")
    assert_same(env.msg, msg)
    assert (env.src, env.seq) == (seed, n)


def test_protocol_depends_on_numpy_msgpack_zstandard_only():
    import subprocess
    import sys

    code = (
        "import sys; import protocol, protocol.deltas, protocol.keys; "
        "bad = [m for m in ('torch', 'zenoh', 'mcnd', 'cv2', 'open3d') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_loop_messages_check_their_geometry():
    import dataclasses

    from protocol.messages import AlignmentResult, CheckPacket, FrameAnnouncement, LoopAck

    pkt = SAMPLES["check_pkt"]
    bad_pts = pkt.points.copy()
    bad_pts[0, 2] = -5  # behind the camera
    nan_kp = pkt.keypoints.copy()
    nan_kp[1, 0] = np.nan
    zero_n = pkt.normals.copy()
    zero_n[0] = 0
    huge = dataclasses.replace(
        pkt,
        keypoints=np.zeros((5000, 2), np.float16),
        points=np.ones((5000, 3), np.int16),
        features=np.zeros((5000, 64), np.uint8),
    )
    for forged in (
        dataclasses.replace(pkt, points=bad_pts),
        dataclasses.replace(pkt, keypoints=nan_kp),
        dataclasses.replace(pkt, normals=zero_n),
        dataclasses.replace(pkt, points=pkt.points[:3]),  # M disagrees across fields
        dataclasses.replace(pkt, points=pkt.points.astype(np.float32)),  # not millimetres
        huge,
    ):
        frame = encode(forged, 1, 1, validate=False)
        with pytest.raises(ProtocolError):
            decode(frame, channel="loop")
    res = SAMPLES["align_res"]
    for forged in (
        dataclasses.replace(res, inliers=200),
        dataclasses.replace(res, icp_fitness=1.5),
        dataclasses.replace(res, rmse_m=-1.0),
    ):
        with pytest.raises(ProtocolError):
            decode(encode(forged, 1, 1, validate=False))
    with pytest.raises(ProtocolError, match="kind"):
        decode(encode(LoopAck(request_id=1, kind="nope"), 1, 1, validate=False))
    ann = SAMPLES["frame_ann"]
    assert isinstance(ann, FrameAnnouncement) and isinstance(res, AlignmentResult)
    assert isinstance(pkt, CheckPacket)
    for forged in (
        dataclasses.replace(ann, root=2),
        dataclasses.replace(ann, component=[2, 1, 4]),
        dataclasses.replace(ann, edge_agents=np.array([[1, 1], [2, 4]], np.int64)),
    ):
        with pytest.raises(ProtocolError):
            decode(encode(forged, 1, 1, validate=False))
