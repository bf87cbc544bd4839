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
    assert np.abs(a - b).max() < 1e-7  # dropping the velocity alone gives 6e-6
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


def shared_objects(state) -> dict[str, int]:
    """The objects a state references more than once, by type: {} when it is a tree but
    for immutable objects and those save_state_atomic keeps one of itself (arrays,
    tensors, spilled buffers, PNG bytes). A save keeps no memo (fast mode): anything
    else shared would load as two objects."""
    import collections
    import functools
    import pickle
    import types

    from mcnd.tracking.spill import Spilled
    from mcnd.tracking.tracker import _Png

    atoms = (str, bytes, int, float, complex, bool, type(None), type, types.FunctionType)
    atoms += (types.BuiltinFunctionType, functools.partial, np.dtype, torch.dtype)
    atoms += (torch.device,)
    kept = (np.ndarray, torch.Tensor, Spilled, _Png)

    def immutable(o) -> bool:
        if isinstance(o, (tuple, frozenset)):
            return all(immutable(x) for x in o)
        return isinstance(o, atoms)

    saver, hits = ck._StateSaver(fast=False), collections.Counter()

    class Counting(pickle._Pickler):  # the Python pickler: its memo is visible
        def reducer_override(self, obj):
            return saver.reduce(obj)

        def persistent_id(self, obj):  # storages as torch.save writes them: by reference
            return id(obj) if isinstance(obj, (torch.UntypedStorage, torch.TypedStorage)) else None

        def save(self, obj, save_persistent_id=True):
            if id(obj) in self.memo and not immutable(obj) and not isinstance(obj, kept):
                hits[type(obj).__name__] += 1
            super().save(obj, save_persistent_id)

    class Sink:
        def write(self, b):
            return len(b)

    Counting(Sink(), protocol=2).dump(state)
    return dict(hits)


def test_a_resume_state_is_a_tree_but_for_its_data(tiny_scene, tmp_path, one_thread):
    """A pipeline's snapshot (field, optimiser, keyframe store, tracker with keyframes
    spilled) and a loop manager's state with a peer in its graph share no object but
    arrays and tensors: saved without a memo they load as they were (a shared dict or
    record would come back as two; this fails then, before a resume does)."""
    from mcnd.collab.frames import InterAgentEdge
    from mcnd.collab.loops import LoopManager, LoopParams

    seq = open_sequence(tiny_scene / "agent1")
    cfg = load_config("cpu", overrides=CHEAP + ["mapping.kf_every=3", "tracking.window=3"])
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, False))
    for i in range(N_FRAMES):
        pipe.step(seq.frame(i))
    assert len(pipe.pose_source.kfs) > 3  # some keyframes out of the window: spilled
    m = LoopManager(1, seq.intrinsics, lambda k: np.eye(4), LoopParams(), lambda: 0.0)
    desc = np.ones(8, np.float32)
    m.add_own_keyframe(0, desc, None)
    m.graph.add(InterAgentEdge(1, 0, 2, 3, np.eye(4), 40, 0.01))
    m._resolve()
    state = {"pipeline": pipe.snapshot(), "loops": m.state_dict(), "kfs": {0: (0, 0.0, desc)}}
    assert shared_objects(state) == {}
    back = _roundtrip(tmp_path, state)
    same = state["loops"]["own_desc"][0] is desc  # one array in both parts (or a copy)
    assert (back["kfs"][0][2] is back["loops"]["own_desc"][0]) == same
    assert shared_objects({"a": (d := {}), "b": d}) == {"dict": 1}  # the check can fail


def test_a_save_holds_no_memo_of_every_object_yet_keeps_shared_data_one(tmp_path):
    """Thousands of small records (a tracker's edges and keyframes): the save's heap peak
    is well under the memo's (which keeps every object pickled and each reduce's tuples
    alive until the dump ends); an array, tensor or spilled buffer held twice still
    loads as one object; a cycle (fast mode cannot write it) is saved with the memo."""
    import tracemalloc

    from mcnd.tracking.spill import Spilled, SpillFile
    from mcnd.tracking.tracker import _Edge

    spill = SpillFile(tmp_path)
    rows = lambda i: np.full((300, 3), i, np.float32)  # noqa: E731
    edges = {
        (i, i + 1): _Edge(None, None, spilled=Spilled.raw(spill, rows(i))) for i in range(2000)
    }
    small = [{"i": i, "a": np.arange(3.0) + i, "pose": (1.0, float(i))} for i in range(2000)]
    state = {"format": 1, "edges": edges, "small": small}

    def peak(fast: bool) -> int:
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            with open(tmp_path / f"{fast}.pt", "wb") as f:
                ck._StateSaver(fast=fast).write(state, f)
            return tracemalloc.get_traced_memory()[1] - base
        finally:
            tracemalloc.stop()

    memo, fast = peak(False), peak(True)
    assert fast < 0.6 * memo, (fast, memo)
    spill.close()
    for name in ("False.pt", "True.pt"):
        back = ck.load_state(tmp_path / name)
        e = back["edges"][(7, 8)]
        assert type(e) is _Edge and np.array_equal(e.spilled, rows(7))
        assert back["small"][5]["pose"] == (1.0, 5.0) and back["small"][5]["a"][0] == 5.0
    t, a = torch.arange(3.0), np.zeros(5)
    spill = SpillFile(tmp_path)
    sp = Spilled.raw(spill, rows(1))
    ck.save_state_atomic(tmp_path / "s.pt", {"format": 1, "x": [t, a, sp], "y": (t, a, sp)})
    back = ck.load_state(tmp_path / "s.pt")
    assert all(p is q for p, q in zip(back["x"], back["y"], strict=True))
    loop: list = [t]
    loop.append(loop)
    ck.save_state_atomic(tmp_path / "c.pt", {"format": 1, "loop": loop})
    back = ck.load_state(tmp_path / "c.pt")["loop"]
    assert back[1] is back and torch.equal(back[0], t)
    spill.close()


def test_a_saver_and_what_it_holds_go_when_the_save_returns(tmp_path, monkeypatch):
    """No reference cycle through the saver: the spilled-buffer extents and the objects
    it keeps (O(keyframes)) are freed at once, not when the cyclic GC gets to them (a
    run saving every 20 frames held +12 MB at frame 300 while they waited)."""
    import gc
    import weakref

    refs = []
    init = ck._StateSaver.__init__

    def tracked(self, *a, **k):
        init(self, *a, **k)
        refs.append(weakref.ref(self))

    monkeypatch.setattr(ck._StateSaver, "__init__", tracked)
    gc.collect()
    gc.disable()
    try:
        state = {"format": 1, "t": [torch.ones(2000) * i for i in range(3)], "a": np.ones(9000)}
        ck.save_state_atomic(tmp_path / "s.pt", state)
        assert len(refs) == 1 and refs[0]() is None
    finally:
        gc.enable()
    assert torch.equal(ck.load_state(tmp_path / "s.pt")["t"][2], state["t"][2])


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


def test_a_resumed_weights_server_sends_a_peer_with_an_old_version_a_full_snapshot():
    """The peer holds version 9 from before the crash; the resumed agent numbers past what
    it offered (resume/issued.json) and its encoders start empty, so the peer's base is
    unknown: a full snapshot, then deltas from that; the new deltas do not apply to the
    pre-crash state. Reusing a number instead would leave the peer on stale weights."""
    from protocol.deltas import DeltaEncoder, apply
    from protocol.errors import ProtocolError
    from protocol.messages import WeightsDelta, WeightsFull

    rng = np.random.default_rng(0)
    w = {"submap0.a": rng.normal(size=(64, 4)).astype(np.float32)}
    before = DeltaEncoder()
    held = None
    for v in range(1, 10):
        w = {k: x + 0.01 * rng.normal(size=x.shape).astype(np.float32) for k, x in w.items()}
        held = apply(held, before.encode(w, version=v, since=held.version if held else 0))
    assert held.version == 9
    # the resumed agent restored an older field (checkpointed at version 6) that then
    # trained differently; its versions continue above the 9 it had issued
    restored = {k: x + 0.5 for k, x in w.items()}
    pipe_version = 6
    next_version = max(pipe_version, 9) + 1  # Pipeline.skip_versions_to(issued=9)
    after = DeltaEncoder()
    msg = after.encode(restored, version=next_version, since=held.version)
    assert isinstance(msg, WeightsFull)
    new = apply(held, msg)
    assert new.version == 10 and np.array_equal(new.tensors["submap0.a"], restored["submap0.a"])
    later = {k: x + 0.01 for k, x in restored.items()}
    delta = after.encode(later, version=11, since=new.version)
    assert isinstance(delta, WeightsDelta) and delta.base_version == 10
    with pytest.raises(ProtocolError):
        apply(held, delta)  # never against the pre-crash base
    assert np.abs(apply(new, delta).tensors["submap0.a"] - later["submap0.a"]).max() < 1e-3
    # why the numbering skips: a resumed server that reused 9 answers a peer still at
    # its pre-crash 9 with "nothing new" once its own mirror is at 9
    reuse = DeltaEncoder()
    reuse.encode(restored, version=9, since=0)  # a full snapshot the peer never got
    stale = reuse.encode(restored, version=9, since=9)
    assert isinstance(stale, WeightsDelta) and not stale.entries


def test_pipeline_versions_skip_past_the_issued_ones():
    from mcnd.types import Intrinsics

    intr = Intrinsics(40, 30, 20.0, 20.0, 19.5, 14.5)
    cfg = load_config("cpu", overrides=CHEAP)
    pipe = _pipeline(cfg, intr)
    pipe.skip_versions_to(9)
    assert pipe.field_version() == 10
    pipe.skip_versions_to(3)  # never backwards
    assert pipe.field_version() == 11


def test_loop_manager_state_keeps_own_keyframes_and_the_agent_frame_graph(tmp_path):
    from mcnd.collab.frames import InterAgentEdge
    from mcnd.collab.loops import LoopManager, LoopParams
    from mcnd.types import Intrinsics

    intr = Intrinsics(40, 30, 20.0, 20.0, 19.5, 14.5)
    m = LoopManager(1, intr, lambda k: np.eye(4), LoopParams(), lambda: 0.0)
    m.add_own_keyframe(0, np.ones(8, np.float32), None)
    T = np.eye(4)
    T[0, 3] = 0.5
    m.graph.add(InterAgentEdge(1, 0, 2, 3, T, 40, 0.01))
    m._resolve()
    m._next_id = 5
    assert m.verified(2)
    fresh = LoopManager(1, intr, lambda k: np.eye(4), LoopParams(), lambda: 0.0)
    fresh.load_state_dict(_roundtrip(tmp_path, m.state_dict()))
    assert fresh.verified(2) and fresh._own_ids == [0]
    assert np.allclose(fresh.T_to_global(), m.T_to_global())
    assert fresh._next_id > 5 + 1000  # request ids issued after the state are never reused


def test_resume_writer_bounds_the_share_of_time_spent_saving(tmp_path, monkeypatch):
    from mcnd.agent import checkpoint

    clock = [100.0]
    monkeypatch.setattr(checkpoint.time, "monotonic", lambda: clock[0])
    real_save = checkpoint.save_state_atomic

    def slow_save(path, state):  # a save that takes 2 s of the clock
        real_save(path, state)
        clock[0] += 2.0

    monkeypatch.setattr(checkpoint, "save_state_atomic", slow_save)
    w = checkpoint.ResumeWriter(tmp_path / "state.pt", 10.0, 1, 50, max_share=0.05)
    assert w.interval_s() == 10.0  # nothing saved yet: the period
    clock[0] += 10.0
    assert w.due(5)
    assert w.save(5) == 2.0
    assert w.interval_s() == 40.0  # 2 s / 0.05
    clock[0] += 39.0
    assert not w.due(9)
    clock[0] += 1.0
    assert w.due(9) and w.due(9, force=True)
    assert not w.due(5)  # that frame's state is written
    unbounded = checkpoint.ResumeWriter(tmp_path / "u.pt", 10.0, 1, 50)
    unbounded.save(3)
    assert unbounded.interval_s() == 10.0
    clock[0] += 10.0
    assert unbounded.due(4)


def test_a_resume_state_is_streamed_to_its_file_not_held_whole_in_memory(tmp_path):
    """save_state_atomic writes torch.save straight into the tmp file: the Python heap at
    its peak holds no copy of the file (before: a BytesIO of the whole file, then its
    getvalue copy, ~2x the tensors' bytes at the peak); a writer that fails leaves the
    previous state in place."""
    import tracemalloc

    big = torch.arange(4_000_000, dtype=torch.float32)  # 16 MB, a storage record
    small = np.arange(1000, dtype=np.float64)  # pickled inline with the rest
    p = tmp_path / "state.pt"
    tracemalloc.start()
    try:
        ck.save_state_atomic(p, {"format": 1, "t": big, "a": small})
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 0.25 * big.numel() * 4, peak  # no buffer of the file on the heap
    back = ck.load_state(p)
    assert torch.equal(back["t"], big) and np.array_equal(back["a"], small)

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    with pytest.raises(RuntimeError):
        ck.save_state_atomic(p, {"format": 1, "x": Unpicklable()})
    assert torch.equal(ck.load_state(p)["t"], big)  # the previous state, whole
    assert [q.name for q in tmp_path.iterdir()] == ["state.pt"]  # no tmp file left


def _records(path) -> list[str]:
    """The storage records of a state file (save_state_atomic's layout)."""
    import struct
    import zipfile

    with open(path, "rb") as f:
        head = f.read(64)
        assert head.startswith(ck.MAGIC)
        (zip_len,) = struct.unpack_from("<Q", head, len(ck.MAGIC))
        with zipfile.ZipFile(ck._Window(f.fileno(), 64, zip_len)) as z:
            return [n for n in z.namelist() if "/data/" in n]


@pytest.mark.parametrize("inline_max", [ck.INLINE_MAX_BYTES, -1])
def test_numpy_arrays_round_trip_as_storage_records(tmp_path, monkeypatch, inline_max):
    """Arrays go out as zero-copy tensor records (not inline in data.pkl) and come back
    with their dtype, shape, values and memory order: bool, 0-d, empty, non-contiguous,
    Fortran-ordered, read-only, big-endian, structured, datetime; object arrays and
    those up to INLINE_MAX_BYTES stay pickled inline (-1: every array a record)."""
    from mcnd.tracking.tracker import _Png

    monkeypatch.setattr(ck, "INLINE_MAX_BYTES", inline_max)
    rng = np.random.default_rng(0)
    f64 = rng.normal(size=(60, 50))
    ro = np.frombuffer(rng.bytes(6000), np.uint8)
    arrays = {
        "f64": f64,
        "f32": f64.astype(np.float32),
        "f16": f64.astype(np.float16),
        "bool": rng.random(7000) > 0.5,
        "u16": rng.integers(0, 60000, (40, 70)).astype(np.uint16),
        "i8": rng.integers(-100, 100, 9000).astype(np.int8),
        "c64": (f64 + 1j * f64).astype(np.complex64),
        "strided": f64[::2, ::3],
        "reversed": f64[::-1],
        "fortran": np.asfortranarray(f64),
        "readonly": ro,
        "bigendian": f64.astype(">f8"),
        "record": np.zeros(500, [("a", "<i4"), ("b", "<f8")]),
        "dates": np.arange(1000).astype("datetime64[s]"),
        "zero_d": np.array(2.5),
        "zero_d_bool": np.array(True),
        "empty": np.zeros((0, 3), np.float32),
        "objects": np.array([1, "a", None], dtype=object),
    }
    arrays["record"]["b"] = rng.normal(size=500)
    png = _Png.of(rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    state = {"format": 1, **arrays, "again": f64, "png": png, "nested": [{"x": f64[:5]}]}
    ck.save_state_atomic(tmp_path / "state.pt", state)
    back = ck.load_state(tmp_path / "state.pt")
    for k, a in arrays.items():
        b = back[k]
        assert type(b) is np.ndarray and b.dtype == a.dtype and b.shape == a.shape, k
        assert b.tolist() == a.tolist() if a.dtype.hasobject else b.tobytes() == a.tobytes(), k
        assert b.flags.f_contiguous == a.flags.f_contiguous or a.flags.c_contiguous, k
    assert back["fortran"].flags.f_contiguous and not back["fortran"].flags.c_contiguous
    assert back["again"] is back["f64"]  # one object, stored once, as pickle does
    assert np.array_equal(back["nested"][0]["x"], f64[:5])
    assert isinstance(back["png"], _Png) and back["png"].data == png.data
    big = [k for k, a in arrays.items() if a.nbytes > inline_max and not a.dtype.hasobject]
    # each big array a record of its own, the PNG's bytes one more, nested's slice one
    assert len(_records(tmp_path / "state.pt")) == len(big) + 1 + (inline_max < 0)


def test_numpy_arrays_and_png_bytes_are_not_copied_into_the_pickle(tmp_path):
    """A 16 MB array and 8 MB of PNG bytes: the save's Python heap peak holds neither
    (torch.save pickles them inline: data.pkl in a BytesIO, then its getvalue copy)."""
    import tracemalloc

    from mcnd.tracking.tracker import _Png

    a = np.arange(2_000_000, dtype=np.float64)
    png = _Png(np.random.default_rng(0).bytes(8_000_000))
    tracemalloc.start()
    try:
        ck.save_state_atomic(tmp_path / "state.pt", {"format": 1, "a": a, "png": png})
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2_000_000, peak
    back = ck.load_state(tmp_path / "state.pt")
    assert np.array_equal(back["a"], a) and back["png"].data == png.data


@pytest.mark.parametrize("kernel_copy", [True, False])
def test_spilled_buffers_are_copied_file_to_file_and_load_without_the_spill(
    tmp_path, monkeypatch, kernel_copy
):
    """Spilled keyframe buffers (PNG bytes, raw arrays, tensors) go from the spill file
    into the state's blob without passing through the heap (copy_file_range, or 1 MB at
    a time where it fails: another filesystem); the state loads after the spill file is
    gone, as what Spilled pickles as (_Png, array, tensor)."""
    import os
    import tracemalloc

    from mcnd.tracking.spill import Spilled, SpillFile
    from mcnd.tracking.tracker import _Png

    if not kernel_copy:

        def no_copy_file_range(*a):
            raise OSError(18, "Invalid cross-device link")

        monkeypatch.setattr(os, "copy_file_range", no_copy_file_range)

    rng = np.random.default_rng(1)
    spill = SpillFile(tmp_path)
    depth = rng.random((1000, 2000), dtype=np.float32)  # 8 MB
    png = rng.bytes(4_000_000)
    flow = torch.randn(300_000, 2)
    small = rng.random((3, 4))
    s_png, s_depth = Spilled.png(spill, png), Spilled.raw(spill, depth)
    s_flow, s_small = Spilled.raw(spill, flow), Spilled.raw(spill, small)
    state = {"format": 1, "kfs": [s_png, s_depth, s_flow, s_small], "dup": s_depth}
    p = tmp_path / "state.pt"
    tracemalloc.start()
    try:
        ck.save_state_atomic(p, state)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2_000_000, peak  # reading them back: 14.4 MB
    spill.close()
    back = ck.load_state(p)
    b_png, b_depth, b_flow, b_small = back["kfs"]
    assert isinstance(b_png, _Png) and b_png.data == png
    assert type(b_depth) is np.ndarray and b_depth.dtype == np.float32
    assert np.array_equal(b_depth, depth) and back["dup"] is b_depth
    assert isinstance(b_flow, torch.Tensor) and torch.equal(b_flow, flow)
    assert np.array_equal(b_small, small)
    b_depth[0, 0] = 1.0  # writable, as Spilled.array gives it
    with open(p, "r+b") as f:  # cut into the blob: one InputError naming the file
        f.truncate(p.stat().st_size - 1000)
    with pytest.raises(InputError, match="state.pt: unreadable resume state"):
        ck.load_state(p)


def test_a_state_written_before_this_layout_still_loads(tmp_path):
    """resume/state.pt from before (a plain torch.save, numpy and PNG bytes inline) is
    user data in a run folder: load_state still reads it."""
    from mcnd.tracking.tracker import _Png

    a = np.random.default_rng(2).normal(size=(100, 100))
    png = _Png.of(np.zeros((20, 30), np.uint16))
    p = tmp_path / "state.pt"
    with open(p, "wb") as f:
        torch.save({"format": 1, "a": a, "png": png, "t": torch.ones(3)}, f)
    back = ck.load_state(p)
    assert np.array_equal(back["a"], a) and back["png"].data == png.data
    assert torch.equal(back["t"], torch.ones(3))


def test_slotted_tracker_records_of_an_older_state_load_or_fail_in_one_line(tmp_path):
    """The tracker's records have __slots__ now: a state holding them as the version
    before pickled them (the instance __dict__) loads through load_state; one that lacks a
    field this version needs is one InputError line naming the file, not a traceback."""
    import copyreg

    from mcnd.tracking.tracker import _Edge

    class Old:  # pickles as a pre-__slots__ _Edge did
        def __init__(self, state):
            self.state = state

        def __reduce__(self):
            return copyreg._reconstructor, (_Edge, object, None), self.state

    t, w = torch.zeros(300, 2), torch.ones(300)
    p = tmp_path / "state.pt"
    ck.save_state_atomic(p, {"format": 1, "e": Old({"target": t, "weight": w, "loop": False})})
    e = ck.load_state(p)["e"]
    assert type(e) is _Edge and e.rel is None and torch.equal(e.tensors("cpu")[1], w)
    ck.save_state_atomic(p, {"format": 1, "e": Old({"loop": True})})
    with pytest.raises(InputError, match="state.pt: unreadable resume state") as err:
        ck.load_state(p)
    assert "\n" not in str(err.value) and "without target" in str(err.value)
