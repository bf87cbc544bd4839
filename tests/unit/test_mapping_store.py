"""Keyframe database: stride grid, bounded memory, sampling, pose updates; checkpoint I/O."""

from __future__ import annotations

import numpy as np
import pytest
import torch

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


def _step_frame(i: int, h=48, w=64) -> Frame:
    """A wall at 2 m with a box face at 1.5 m on the right half (a depth edge at u = 32);
    colour codes the pixel (u, v) and i."""
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, w // 2 :] = 1.5
    depth[0, 0] = 0.0  # invalid
    v, u = np.mgrid[0:h, 0:w]
    rgb = np.stack([u * 3, v * 5, np.full_like(u, i)], -1).astype(np.uint8)
    return Frame(i, i / 30.0, rgb, depth, np.eye(4))


def test_edge_pixels_are_off_grid_on_the_step_and_capped():
    from mcnd.mapping.keyframes import edge_pixels_of

    f = _step_frame(0)
    e = edge_pixels_of(f.depth, 40.0, 2.5, 4, 10_000)
    assert len(e) > 0 and set(np.unique(e[:, 0])) <= {31, 32}  # both sides of the edge
    assert not ((e[:, 0] % 4 == 2) & (e[:, 1] % 4 == 2)).any()  # no grid pixel
    assert len(edge_pixels_of(f.depth, 40.0, 2.5, 4, 7)) == 7
    # a flat wall with kinect-like noise (8 mm at 2.3 m) has no edge; a wall at 80 degrees has
    rng = np.random.default_rng(0)
    flat = (2.3 + 0.008 * rng.standard_normal((48, 64))).astype(np.float32)
    assert len(edge_pixels_of(flat, 228.5, 2.5, 4, 10_000)) == 0
    u = np.arange(64, dtype=np.float32)
    graze = np.tile(2.0 + u * (2.0 / 228.5) * np.tan(np.deg2rad(80)), (48, 1))
    assert len(edge_pixels_of(graze, 228.5, 2.5, 4, 10_000)) > 0.5 * 48 * 64


def test_store_samples_edge_pixels_and_round_trips():
    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    st = KeyframeStore(intr, stride=4, max_keyframes=3, edge_pixels=50)
    for i in range(5):
        st.add(i, _step_frame(i), np.eye(4))
    assert st.evicted == 2 and st.edge_counts() == [50, 50, 50]
    assert st.nbytes() > KeyframeStore(intr, 4, 3).nbytes() + 3 * 50 * 11 - 1
    gen = torch.Generator().manual_seed(0)
    s = st.sample(4000, [0, 1, 2], gen)
    uv = s.uv.long()
    # every sample carries the colour and depth of its own pixel and keyframe
    assert torch.equal((s.rgb[:, 0] * 255).round().long(), uv[:, 0] * 3)
    assert torch.equal((s.rgb[:, 1] * 255).round().long(), uv[:, 1] * 5)
    assert torch.equal((s.rgb[:, 2] * 255).round().long(), torch.tensor(st.ids)[s.slot])
    torch.testing.assert_close(s.depth, torch.where(uv[:, 0] >= 32, 1.5, 2.0))
    off_grid = ((uv % 4) != 2).any(-1).float().mean().item()
    assert abs(off_grid - 50 / (st.uv.shape[0] + 50)) < 0.02  # uniform over grid + edges
    st2 = KeyframeStore(intr, stride=4, max_keyframes=3, edge_pixels=50)
    st2.load_state_dict(st.state_dict())
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    a, b = st.sample(300, [0, 2], g1), st2.sample(300, [0, 2], g2)
    assert torch.equal(a.uv, b.uv) and torch.equal(a.depth, b.depth)
    st2.add(9, _step_frame(9), np.eye(4))  # grows past the loaded rows
    assert st2.edge_counts() == [50, 50, 50] and st2.ids[-1] == 9
    with pytest.raises(ValueError):
        KeyframeStore(intr, stride=4, max_keyframes=3).load_state_dict(st.state_dict())
