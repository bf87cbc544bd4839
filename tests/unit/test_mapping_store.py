"""Keyframe database: stride grid, bounded memory, sampling, pose updates; checkpoint I/O."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from fresh_process import run_fresh

from mcnd.agent.checkpoint import load_checkpoint, save_checkpoint, write_atomic
from mcnd.mapping.keyframes import KeyframeStore
from mcnd.types import Frame, Intrinsics


def _frame(i: int, h=24, w=32) -> Frame:
    rgb = np.full((h, w, 3), i, np.uint8)
    depth = np.full((h, w), 1.0 + i, np.float32)
    return Frame(i, i / 30.0, rgb, depth, np.eye(4))


def test_store_bounded_and_samples():
    intr = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    st = KeyframeStore(intr, stride=4, max_keyframes=5)
    assert st.grid_hw == (6, 8)
    for i in range(12):
        T = np.eye(4)
        T[0, 3] = i
        st.add(i, _frame(i), T)
        assert len(st) <= 5
    assert st.evicted == 7 and st.ids[0] == 0 and st.ids[-1] == 11
    nb = st.nbytes()
    for i in range(12, 40):
        st.add(i, _frame(i % 200), np.eye(4))
    assert st.nbytes() == nb  # memory stays bounded
    s = st.sample(100, list(range(len(st))), torch.Generator().manual_seed(0))
    assert s.uv.shape == (100, 2) and s.rgb.shape == (100, 3) and s.depth.shape == (100,)
    # each sampled pixel's colour/depth belongs to the keyframe of its slot
    ids = torch.tensor(st.ids)[s.slot]
    torch.testing.assert_close(s.depth, 1.0 + (ids % 200).float())
    assert st.set_pose(st.ids[2], np.diag([1.0, 1, 1, 1]) * 2) and not st.set_pose(999, np.eye(4))
    assert st.depth_images().shape == (5, 6, 8)
    # after the evictions (rows moved up in place) each row is still its keyframe's
    a = st.to_arrays()
    for slot, kf in enumerate(st.ids):
        assert (a["depth"][slot] == 1.0 + kf % 200).all() and (a["rgb"][slot] == kf % 200).all()
    assert nb == 5 * 48 * 7 + 5 * 16 * 8  # the rows in use: 48 pixels of rgb + depth, poses


_RESIDENCY = """
import os
import struct

import numpy as np
import torch

from test_mapping_store import _frame
from mcnd.mapping.keyframes import KeyframeStore
from mcnd.types import Intrinsics


def resident(t):  # bytes of t's storage in pages present in RAM (/proc/self/pagemap bit 63)
    page = os.sysconf("SC_PAGE_SIZE")
    a = t.untyped_storage().data_ptr()
    lo, hi = a // page, (a + t.untyped_storage().nbytes() - 1) // page
    with open("/proc/self/pagemap", "rb") as f:
        f.seek(lo * 8)
        raw = f.read((hi - lo + 1) * 8)
    return page * sum(v >> 63 for v in struct.unpack(f"{hi - lo + 1}Q", raw))


intr = Intrinsics(320, 240, 200.0, 200.0, 159.5, 119.5)
st = KeyframeStore(intr, stride=2, max_keyframes=1000)  # 19200 pixels: 134 kB a row
for i in range(33):
    st.add(i, _frame(i, 240, 320), np.eye(4))
    if i == 0:
        ptr = st._depth.data_ptr()
print(st._depth.data_ptr() == ptr, st._depth.shape[0], st.reserved_bytes())
print(resident(st._depth), resident(st._rgb))
"""


@pytest.mark.skipif(not Path("/proc/self/pagemap").exists(), reason="Linux pagemap")
def test_store_reserves_its_rows_once_and_only_written_rows_are_resident():
    """On the CPU the pixel buffers are made once for max_keyframes + 1 rows with
    torch.empty (no copy as keyframes come, nor on eviction), and only the rows written
    are resident: the growth by torch.cat to a doubled capacity of zeros held up to 2x.
    Residency is measured in a fresh process: in this one the buffers can land in heap
    pages earlier tests made resident (the CI's full run saw 30 MB of the rgb rows)."""
    p = run_fresh(_RESIDENCY)
    assert p.returncode == 0, p.stderr
    same, rows, reserved = p.stdout.split("\n")[0].split()
    depth, rgb = (int(v) for v in p.stdout.split("\n")[1].split())
    assert same == "True" and int(rows) == 1001 and int(reserved) == 1001 * 19200 * 7
    row = 19200 * 4  # depth, float32
    used = 33 * row
    assert used <= depth <= used + 2 * 4096 + row  # the 33 rows, not 64
    assert rgb <= 33 * 19200 * 3 + 3 * 4096
    small = KeyframeStore(Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5), 4, max_keyframes=3)
    for i in range(6):  # at the cap: evictions move rows in the same buffers
        small.add(i, _frame(i), np.eye(4))
        if i == 0:
            ptr = small._rgb.data_ptr()
    assert small._rgb.data_ptr() == ptr and small._rgb.shape[0] == 4 and len(small) == 3


def test_checkpoint_round_trip_and_atomic(tmp_path):
    state = {"submap0.w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    kfs = {"ids": np.array([0, 3]), "poses": np.stack([np.eye(4)] * 2)}
    save_checkpoint(tmp_path / "ck", state, kfs, {"field_version": 4})
    s2, k2, v2 = load_checkpoint(tmp_path / "ck")
    np.testing.assert_array_equal(s2["submap0.w"], state["submap0.w"])
    assert v2 == {"field_version": 4} and list(k2["ids"]) == [0, 3]
    write_atomic(tmp_path / "x.txt", b"abc")
    assert (tmp_path / "x.txt").read_bytes() == b"abc"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".x.txt")]


def test_tum_writer_identity(tmp_path):
    from mcnd.eval.trajectory import write_tum

    write_tum(tmp_path / "t.txt", np.eye(4)[None], [1.5])
    line = (tmp_path / "t.txt").read_text().strip().split()
    assert [float(v) for v in line] == [1.5, 0, 0, 0, 0, 0, 0, 1]


def _coded_frame(i: int, h=24, w=32) -> Frame:
    """Colour and depth code the pixel (u, v) and the frame i."""
    v, u = np.mgrid[0:h, 0:w]
    rgb = np.stack([u * 7, v * 9, np.full_like(u, i)], -1).astype(np.uint8)
    depth = (1.0 + 0.01 * u + 0.1 * v + i).astype(np.float32)
    return Frame(i, i / 30.0, rgb, depth, np.eye(4))


def test_sample_stride_trains_on_a_denser_grid_and_shows_the_stride_grid():
    intr = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    ref = KeyframeStore(intr, stride=4, max_keyframes=3)
    st = KeyframeStore(intr, stride=4, max_keyframes=3, sample_stride=2)
    for i in range(5):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        ref.add(i, _coded_frame(i), T)
        st.add(i, _coded_frame(i), T)
    assert st.ids == ref.ids and st.grid_hw == ref.grid_hw and torch.equal(st.uv, ref.uv)
    # everything but the training rays sees the stride-4 grid, as without sample_stride
    assert torch.equal(st.depth_images(), ref.depth_images())
    assert torch.equal(st.depth_image(1), ref.depth_image(1))
    a, b = st.to_arrays(), ref.to_arrays()
    for k in ("rgb", "depth", "uv", "poses"):
        np.testing.assert_array_equal(a[k], b[k])
    box = [(np.array([-9.0, -9, 6.75]), np.array([9.0, 9, 9]))]  # only frame 4 is this deep
    assert st.slots_seeing(box) == ref.slots_seeing(box) == [st.ids.index(4)]
    assert st.nbytes() - 3 * 16 * 8 == 4 * (ref.nbytes() - 3 * 16 * 8)  # 4x the pixels
    s = st.sample(4000, [0, 1, 2], torch.Generator().manual_seed(0))
    uv = s.uv.long()
    assert torch.equal((s.rgb[:, 0] * 255).round().long(), uv[:, 0] * 7)
    assert torch.equal((s.rgb[:, 1] * 255).round().long(), uv[:, 1] * 9)
    ids = torch.tensor(st.ids)[s.slot]
    assert torch.equal((s.rgb[:, 2] * 255).round().long(), ids)
    torch.testing.assert_close(s.depth, 1.0 + 0.01 * uv[:, 0] + 0.1 * uv[:, 1] + ids)
    assert len({tuple(p) for p in uv.tolist()}) == 16 * 12  # the whole stride-2 grid
    on_ref = ((uv % 4) == 2).all(-1).float().mean().item()
    assert abs(on_ref - 0.25) < 0.03
    st2 = KeyframeStore(intr, stride=4, max_keyframes=3, sample_stride=2)
    st2.load_state_dict(st.state_dict())
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(st.sample(50, [0, 2], g1).uv, st2.sample(50, [0, 2], g2).uv)
    with pytest.raises(ValueError):
        ref.load_state_dict(st.state_dict())
    with pytest.raises(ValueError):
        KeyframeStore(intr, stride=4, max_keyframes=3, sample_stride=3)


def _seeing_all(st: KeyframeStore, boxes, stride: int = 4) -> list[int]:
    """slots_seeing's answer tested on every keyframe (no kept answers)."""
    return [i for i, row in enumerate(st._inside(list(range(len(st))), boxes, stride)) if row.any()]


def test_slots_seeing_keeps_answers_until_a_pose_changes_or_a_keyframe_goes():
    intr = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    st = KeyframeStore(intr, stride=4, max_keyframes=12)
    rng = np.random.default_rng(0)
    a = (np.array([-1.0, -1, 0]), np.array([1.5, 1, 3]))
    b = (np.array([1.2, -1, 0]), np.array([4.0, 1, 3]))
    calls = 0
    for i in range(40):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        f = _frame(i % 3)
        st.add(i, Frame(i, i / 30, f.rgb, rng.uniform(0.5, 3, (24, 32)).astype(np.float32)), T)
        if i % 4 == 1:  # a moved keyframe (tracker, loop closure) and one set to its own pose
            k = st.ids[int(rng.integers(len(st)))]
            Tk = np.eye(4)
            Tk[0, 3] = rng.uniform(-1, 5)
            st.set_pose(k, Tk)
            st.set_pose(st.ids[0], st.pose(0))
        for boxes in ([a], [b], [a, b], [(a[0], a[1] + 0.5 * (i % 2))]):  # a box that grows
            got = st.slots_seeing(boxes)
            assert got == _seeing_all(st, boxes)
            calls += bool(got)
    assert calls > 60 and st.evicted == 28
    # the next call on the same boxes tests nothing again; a moved keyframe is tested again
    seen = st.slots_seeing([a, b])
    n_tested = []
    orig = st._inside
    st._inside = lambda slots, *x: n_tested.append(len(slots)) or orig(slots, *x)
    assert st.slots_seeing([a, b]) == seen and n_tested == []
    T = np.eye(4)
    T[0, 3] = 10.0  # out of both boxes
    st.set_pose(st.ids[3], T)
    got = st.slots_seeing([a, b])
    assert n_tested == [1] and 3 not in got and got == _seeing_all(st, [a, b])


def test_poses_are_rows_of_one_buffer_and_follow_adds_evictions_and_updates():
    """The poses live in one (capacity, 4, 4) buffer written in place (not a small array a
    slot re-made at each update, issue #11): every reader gives what a list of poses would,
    through evictions, updates and a state round trip (whose "poses" stays a list)."""
    intr = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    st = KeyframeStore(intr, stride=4, max_keyframes=6)
    rng = np.random.default_rng(3)
    ref: dict[int, np.ndarray] = {}  # what the store must hold, by keyframe id
    for i in range(40):
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3)
        st.add(i, _frame(i), T.astype(np.float32) if i % 3 == 0 else T)
        ref[i] = T.astype(np.float32).astype(np.float64) if i % 3 == 0 else T.copy()
        T[0, 3] = 99.0  # the caller's array is not held
        if i % 4 == 1:  # an update of a held keyframe
            k = st.ids[int(rng.integers(len(st)))]
            P = rng.normal(size=(4, 4))
            assert st.set_pose(k, P)
            ref[k] = P
        assert not st.set_pose(-1, np.eye(4))
        want = np.stack([ref[k] for k in st.ids])
        assert np.array_equal(np.stack([st.pose(s) for s in range(len(st))]), want)
        assert np.array_equal(st.poses_tensor(torch.float64).numpy(), want)
        assert all(np.array_equal(p, ref[k]) for k, p in st.poses().items())
        assert np.array_equal(st.to_arrays()["poses"], want)
    assert st.evicted == 34 and st._poses.shape[0] < 16
    held = st.pose(0)
    st.set_pose(st.ids[0], np.zeros((4, 4)))
    assert np.array_equal(held, want[0])  # a pose handed out is a copy
    s = st.state_dict()
    assert isinstance(s["poses"], list) and len(s["poses"]) == len(st)
    again = KeyframeStore(intr, stride=4, max_keyframes=6)
    again.load_state_dict(s)
    assert np.array_equal(again.to_arrays()["poses"], st.to_arrays()["poses"])
    again.add(99, _frame(9), np.eye(4))
    assert np.array_equal(again.pose(len(again) - 1), np.eye(4)) and len(again) == 6
    with pytest.raises(IndexError):
        st.pose(len(st))
