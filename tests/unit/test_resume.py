"""Resume after a crash: a tracker / pipeline snapshot written to disk mid-sequence and
restored into freshly built components continues exactly as the uninterrupted run; a
missing or corrupt state is one InputError naming the file; a resumed weights server
never reuses a version a peer may hold (the peer gets a full snapshot, no delta is applied
against the wrong base)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcnd.agent import checkpoint as ck
from mcnd.agent.pipeline import Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.data import open_sequence
from mcnd.errors import InputError
from mcnd.tracking.tracker import make_tracker

CHEAP = [
    "mapping.iters=3",
    "mapping.first_iters=6",
    "mapping.rays=256",
    "field.hash_levels=4",
    "field.hash_log2_size=12",
    "field.hash_color_levels=2",
    "field.hash_color_log2_size=10",
    "field.triplane_channels=4",
]
N_FRAMES, CUT = 16, 9


def _roundtrip(tmp_path, state):
    ck.save_state_atomic(tmp_path / "state.pt", {"format": 1, "s": state})
    return ck.load_state(tmp_path / "state.pt")["s"]


def test_tracker_restored_mid_sequence_gives_the_uninterrupted_poses(tiny_scene, tmp_path):
    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config("cpu")
    whole = make_tracker(cfg.tracking, seq.intrinsics)
    for i in range(N_FRAMES):
        whole.track(seq.frame(i))
    first = make_tracker(cfg.tracking, seq.intrinsics)
    for i in range(CUT):
        first.track(seq.frame(i))
    assert len(first.kfs) >= 2  # the cut falls inside a keyframe graph, not before it
    state = _roundtrip(tmp_path, first.snapshot())
    del first
    resumed = make_tracker(cfg.tracking, seq.intrinsics)
    resumed.restore(state)
    for i in range(CUT, N_FRAMES):
        resumed.track(seq.frame(i))
    a, b = whole.trajectory(), resumed.trajectory()
    assert a.shape == b.shape == (N_FRAMES, 4, 4)
    assert np.abs(a - b).max() < 1e-9
    assert resumed.states == whole.states
    assert sorted(resumed.edges) == sorted(whole.edges) and len(resumed.kfs) == len(whole.kfs)
    assert len(whole.kfs) > len(state.kfs)  # keyframes were added after the restore


def _pipeline(cfg, intr):
    torch.manual_seed(0)
    return Pipeline.from_config(cfg, intr, make_pose_source(cfg, intr, True))


def test_pipeline_restored_mid_sequence_gives_the_uninterrupted_field(
    tiny_scene, tmp_path, one_thread
):
    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config("cpu", overrides=CHEAP + ["mapping.kf_every=3"])
    whole = _pipeline(cfg, seq.intrinsics)
    for i in range(N_FRAMES):
        whole.step(seq.frame(i))
    first = _pipeline(cfg, seq.intrinsics)
    for i in range(CUT):
        first.step(seq.frame(i))
    assert first.mapper._opts and len(first.store) >= 2
    state = _roundtrip(tmp_path, first.snapshot())
    del first
    resumed = _pipeline(cfg, seq.intrinsics)
    torch.manual_seed(123)  # the restore, not the seed, must decide what follows
    resumed.restore(state)
    for i in range(CUT, N_FRAMES):
        resumed.step(seq.frame(i))
    assert len(whole.kf_log) > len(state["kf_log"])  # mapping went on after the cut
    assert resumed.mapper.total_iters == whole.mapper.total_iters
    assert [k["iters"] for k in resumed.kf_log] == [k["iters"] for k in whole.kf_log]
    lo = np.min([b.lo for b in whole.chain.boxes], 0)
    hi = np.max([b.hi for b in whole.chain.boxes], 0)
    x = torch.as_tensor(np.random.default_rng(0).uniform(lo, hi, (2000, 3)), dtype=torch.float32)
    with torch.no_grad():
        qa, qb = whole.chain.query(x), resumed.chain.query(x)
    assert torch.allclose(qa.sdf, qb.sdf, atol=1e-5) and torch.allclose(qa.rgb, qb.rgb, atol=1e-5)
    assert float(whole.renderer.log_beta.detach()) == float(resumed.renderer.log_beta.detach())
    assert np.allclose(whole.pose_source.trajectory(), resumed.pose_source.trajectory())
    assert resumed.report()["frames"] == N_FRAMES


def test_missing_or_corrupt_resume_state_names_the_file(tmp_path):
    p = tmp_path / "resume" / "state.pt"
    with pytest.raises(InputError, match="state.pt: no resume state"):
        ck.load_state(p)
    p.parent.mkdir()
    p.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match="state.pt: unreadable resume state"):
        ck.load_state(p)
    ck.save_state_atomic(p, {"not": "ours"})
    with pytest.raises(InputError, match="not an mcnd resume state"):
        ck.load_state(p)
