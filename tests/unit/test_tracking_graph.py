"""Keyframe graph: pose graph with a loop edge, covisibility, neighbour suppression."""

from __future__ import annotations

import numpy as np
import torch

from mcnd.geometry import se3
from mcnd.tracking import dba, native_ba
from mcnd.tracking.covisibility import rigid_flow, suppress_neighbours
from mcnd.tracking.dba import Camera
from mcnd.tracking.posegraph import pose_graph_optimise


def _circle(n: int) -> torch.Tensor:
    """n world-to-camera poses around a circle of radius 1 m (a closed loop)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        xi = torch.tensor(
            [np.cos(a), 0.1 * np.sin(3 * a), np.sin(a), 0.0, a, 0.0], dtype=torch.float64
        )
        T = se3.exp(torch.cat([torch.zeros(3, dtype=torch.float64), xi[3:]]))
        T[:3, 3] = xi[:3]
        out.append(se3.inv(T))
    return torch.stack(out)


def test_drifted_graph_with_loop_edge_is_pulled_back():
    n = 24
    G_true = _circle(n)
    rng = np.random.default_rng(0)
    # odometry measurements with a constant bias (drift) + noise
    ii = torch.arange(n - 1)
    jj = ii + 1
    Z = G_true[jj] @ se3.inv(G_true[ii])
    bias = torch.tensor([0.002, -0.001, 0.001, 0.0, 0.0, 0.0], dtype=torch.float64)
    noise = torch.tensor(rng.normal(size=(n - 1, 6)) * 3e-3)
    Z_odom = se3.exp(bias + noise) @ Z
    # dead reckoning: the drifted graph
    G = [G_true[0]]
    for k in range(n - 1):
        G.append(Z_odom[k] @ G[-1])
    G = torch.stack(G)
    drift0 = float((se3.inv(G)[:, :3, 3] - se3.inv(G_true)[:, :3, 3]).norm(dim=-1).max())
    assert drift0 > 0.05
    # a loop edge from the last keyframe back to the first, measured exactly
    loop_ii, loop_jj = torch.tensor([n - 1]), torch.tensor([0])
    Z_loop = G_true[loop_jj] @ se3.inv(G_true[loop_ii])
    info = torch.eye(6, dtype=torch.float64).expand(n, 6, 6).clone()
    info[-1] *= 100.0
    fixed = torch.zeros(n, dtype=torch.bool)
    fixed[0] = True
    G_opt = pose_graph_optimise(
        G,
        torch.cat([ii, loop_ii]),
        torch.cat([jj, loop_jj]),
        torch.cat([Z_odom, Z_loop]),
        info,
        fixed,
    )
    err = (se3.inv(G_opt)[:, :3, 3] - se3.inv(G_true)[:, :3, 3]).norm(dim=-1)
    err0 = (se3.inv(G)[:, :3, 3] - se3.inv(G_true)[:, :3, 3]).norm(dim=-1)
    rms = lambda e: float(e.square().mean().sqrt())
    assert rms(err) < 0.6 * rms(err0)
    assert float(err[-1]) < 0.05 * float(err0[-1])
    # the loop closes: last keyframe lands where the loop edge says
    D = se3.log(se3.inv(Z_loop[0]) @ G_opt[0] @ se3.inv(G_opt[n - 1]))
    assert float(D.norm()) < 0.01
    assert torch.equal(G_opt[0], G[0])


def test_rigid_flow_and_covisibility():
    cam = Camera(250.0, 250.0, 159.5, 119.5)
    v, u = torch.meshgrid(torch.arange(4.0, 240, 8), torch.arange(4.0, 320, 8), indexing="ij")
    grid = torch.stack([u.reshape(-1), v.reshape(-1)], -1).double()
    rays = cam.rays(grid)
    z = torch.full((3, grid.shape[0]), 0.5, dtype=torch.float64)  # 2 m away
    G = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    G[1, 0, 3] = -0.08  # camera 1 moved 8 cm right: flow 250 * 0.08 / 2 = 10 px
    G[2] = se3.exp(torch.tensor([0, 0, 0, 0, np.pi, 0], dtype=torch.float64))  # facing backwards
    cov = rigid_flow(G, z, rays, grid, cam, torch.tensor([0, 0]), torch.tensor([1, 2]), 320, 240)
    assert abs(float(cov.mean_flow[0]) - 10.0) < 1e-6
    assert float(cov.inview[0]) > 0.9
    assert torch.isinf(cov.mean_flow[1]) and float(cov.inview[1]) == 0.0


def test_neighbour_suppression_bounds_and_spreads_picks():
    cands = [(1.0, 10), (1.1, 11), (1.2, 12), (2.0, 30), (3.0, 50), (0.5, 31)]
    assert suppress_neighbours(cands, radius=3, limit=2) == [31, 10]
    assert suppress_neighbours(cands, radius=3, limit=10) == [31, 10, 50]


def test_loop_edges_are_spaced_so_the_edge_budget_lasts():
    from mcnd.tracking.flow import DenseFlow
    from mcnd.tracking.tracker import Tracker, _Edge
    from mcnd.types import Intrinsics

    tr = Tracker(Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5), DenseFlow(), loop_spacing=5)
    e = torch.zeros(1, 2, dtype=torch.float64)
    tr.edges = {(3, 40): _Edge(e, e[:, 0], True), (40, 3): _Edge(e, e[:, 0], True)}
    tr.edges[(41, 42)] = _Edge(e, e[:, 0], False)  # odometry edges do not count
    # a revisit of keyframe ~3 right after the loop edge (3, 40): only far candidates pass
    assert tr._unspaced([2, 7, 8, 20], kid=42) == [8, 20]
    # five keyframes on, the same historical keyframes may get a loop edge again
    assert tr._unspaced([2, 7, 8, 20], kid=45) == [2, 7, 8, 20]
    tr.loop_spacing = 1  # spacing 1: every candidate
    assert tr._unspaced([2, 3, 4], kid=41) == [2, 3, 4]


def test_keyframe_photometric_images_kept_only_in_the_window(tiny_scene):
    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.flow import photometric_image
    from mcnd.tracking.tracker import make_tracker

    seq = open_sequence(tiny_scene / "agent1")
    tr = make_tracker(TrackingConfig(kf_flow_px=2.0), seq.intrinsics)
    for i in range(len(seq)):
        tr.track(seq.frame(i))
    cached = [k for k, kf in enumerate(tr.kfs) if kf.photo.image is not None]
    assert len(tr.kfs) > tr.window + 2
    assert cached == list(range(len(tr.kfs) - tr.window, len(tr.kfs)))
    # an evicted keyframe's image is rebuilt from its own frame, as it was first made
    old = tr.kfs[0]
    term = tr._photo_term([old.photo, tr.kfs[-1].photo], torch.tensor([0]), torch.tensor([1]))
    img = photometric_image(seq.frame(old.frame_index).rgb)
    expect = torch.as_tensor(img.reshape(3, -1), dtype=torch.float32)
    n = seq.intrinsics.width * seq.intrinsics.height
    images = dba.stacked(term.images)  # a list where the BA's C kernels read each frame
    assert torch.equal(images[:, :n], expect)
    assert torch.equal(images[:, n:], tr.kfs[-1].photo.image)


def test_ba_terms_read_the_window_images_in_place_with_the_c_kernels(tiny_scene, monkeypatch):
    """Speed (issue #12): with the BA's C kernels the photometric and depth terms hold the
    window keyframes' own image tensors (no stacked copy for every BA); without them the
    torch code gets the planes stacked, the same values."""
    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.tracker import make_tracker

    if native_ba.kernels() is None:
        import pytest

        pytest.skip("the BA's C kernels are off (MCND_NATIVE=0) or not built (no C compiler)")
    seq = open_sequence(tiny_scene / "agent1")
    tr = make_tracker(TrackingConfig(kf_flow_px=2.0), seq.intrinsics)
    for i in range(len(seq)):
        tr.track(seq.frame(i))
    frames = [kf.photo for kf in tr.kfs[-3:]]
    ii, jj = torch.tensor([0, 1]), torch.tensor([1, 2])
    photo, geo = tr._photo_term(frames, ii, jj), tr._geo_term(frames, ii, jj)
    assert isinstance(photo.images, list) and isinstance(geo.depth, list)
    assert all(a is f.image for a, f in zip(photo.images, frames, strict=True))
    assert all(a is f.geo for a, f in zip(geo.depth, frames, strict=True))
    monkeypatch.setattr(native_ba, "usable", lambda *t: None)
    photo_t, geo_t = tr._photo_term(frames, ii, jj), tr._geo_term(frames, ii, jj)
    assert torch.equal(photo_t.images, dba.stacked(photo.images))
    assert torch.equal(geo_t.depth, dba.stacked(geo.depth))


def test_evicted_keyframes_images_are_reused_and_change_no_pose(tiny_scene, one_thread):
    """Speed (issue #12): the window BA fixes the keyframes just out of the window; their
    derived images come from a small bounded LRU (handed over on eviction) instead of a PNG
    decode and filters in every BA. The trajectory is the one without it, bit for bit."""
    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.tracker import make_tracker

    seq = open_sequence(tiny_scene / "agent1")
    runs = []
    for capacity in (None, 0):
        tr = make_tracker(TrackingConfig(kf_flow_px=2.0), seq.intrinsics)
        if capacity is not None:
            tr._rebuilt.capacity = capacity
        for i in range(len(seq)):
            tr.track(seq.frame(i))
        runs.append(tr)
    reused, rebuilt = runs
    assert len(reused.kfs) > reused.window + 2
    assert reused._rebuilt.hits > 0 and rebuilt._rebuilt.hits == 0
    assert rebuilt._rebuilt.misses > 0 and len(reused._rebuilt._d) <= reused._rebuilt.capacity
    assert np.array_equal(reused.trajectory(), rebuilt.trajectory())


def test_keyframes_out_of_the_window_hold_compact_images_rebuilt_bit_for_bit(tiny_scene):
    """Memory (issue #11, soak): every keyframe is kept for loops and the global BA; out of
    the window it holds no flow images (rebuilt from rgb) and rgb / depth_mm as PNG, each
    rebuilt exactly as the tracker first made it from its frame."""
    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.tracker import _depth_mm, make_tracker

    seq = open_sequence(tiny_scene / "agent1")
    tr = make_tracker(TrackingConfig(kf_flow_px=2.0), seq.intrinsics)
    for i in range(len(seq)):
        tr.track(seq.frame(i))
    old, new = tr.kfs[: -tr.window], tr.kfs[-tr.window :]
    assert len(old) >= 2 and all(kf.image is not None for kf in new)
    for kf in old:
        f = seq.frame(kf.frame_index)
        assert kf.image is None and kf.cloud is None
        grey = tr.flow.prepare(f.rgb)
        img = tr._image(kf)
        assert np.array_equal(img.full, grey.full) and np.array_equal(img.small, grey.small)
        assert np.array_equal(kf.photo.rgb_image(), f.rgb)
        depth = kf.photo.geo_image(keep=False)
        expect = tr._photo_frame(f)
        assert torch.equal(depth, expect.geo_image(keep=False))
        assert np.array_equal(expect.depth_mm, _depth_mm(f.depth))
        # the same keyframe with raw rgb and depth_mm and its flow images (as it was held)
        packed = len(kf.photo.rgb.data) + len(kf.photo.depth_mm.data)
        raw = f.rgb.nbytes + expect.depth_mm.nbytes + grey.full.nbytes + grey.small.nbytes
        assert kf.nbytes() < 0.75 * (kf.nbytes() - packed + raw), (kf.nbytes(), packed, raw)


def test_spilled_keyframes_give_the_same_trajectory_and_pickle_in_memory(tiny_scene, tmp_path):
    """Memory (issue #11, soak): out-of-window keyframes' PNGs and flow-size depth, and
    their edges' flow, live in an unlinked spill file (not in RAM), read back bit for bit:
    the trajectory is the one of a tracker that keeps them in memory; a snapshot pickles
    them as bytes, arrays and tensors (a resume state needs no spill file) and a restored
    tracker spills them again."""
    import io

    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.spill import Spilled
    from mcnd.tracking.tracker import _Png, make_tracker

    seq = open_sequence(tiny_scene / "agent1")
    runs = {}
    for spill in (False, True):
        cfg = TrackingConfig(kf_flow_px=2.0, spill=spill, spill_dir=str(tmp_path))
        tr = make_tracker(cfg, seq.intrinsics)
        for i in range(len(seq)):
            tr.track(seq.frame(i))
        runs[spill] = tr
    mem, disk = runs[False], runs[True]
    assert np.array_equal(mem.trajectory(), disk.trajectory())
    assert list(tmp_path.iterdir()) == []  # the file has no name
    old = disk.kfs[: -disk.window]
    assert len(old) >= 2 and disk.spill.nbytes > 0
    for a, b in zip(mem.kfs[: -mem.window], old, strict=True):
        assert isinstance(b.depth_small, Spilled) and isinstance(b.photo.rgb, Spilled)
        assert isinstance(b.photo.depth_mm, Spilled)
        assert np.array_equal(a.depth(), b.depth()) and b.depth().dtype == np.float32
        assert a.photo.rgb.data == b.photo.rgb.data
        assert np.array_equal(a.photo.rgb_image(), b.photo.rgb_image())
        assert b.nbytes() < a.nbytes() - len(a.photo.rgb.data) - a.depth_small.nbytes + 1
        # the per-point arrays too: one (2, M) and one (3, P) spilled stack, back exactly
        assert b.z_prior is None and isinstance(b.spilled_prior, Spilled)
        assert b.photo.ref is None and isinstance(b.photo.spilled_points, Spilled)
        assert b.nbytes() == 0, b.nbytes()  # nothing of it in memory but handles
        for x, y in [
            *zip(a.prior(mem.dev), b.prior(disk.dev), strict=True),
            *zip(a.photo.points(mem.dev), b.photo.points(disk.dev), strict=True),
        ]:
            assert x.dtype == y.dtype and torch.equal(x, y)
    n_old = len(disk.kfs) - disk.window
    for key, e in disk.edges.items():
        assert isinstance(e.spilled, Spilled) == (max(key) < n_old), key
        assert (e.target is None) == (max(key) < n_old), key
        t, w = e.tensors(disk.dev)
        assert torch.equal(t, mem.edges[key].target) and torch.equal(w, mem.edges[key].weight)
    buf = io.BytesIO()
    torch.save(disk.snapshot(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=False)
    kf = state.kfs[0]
    assert isinstance(kf.photo.rgb, _Png) and isinstance(kf.depth_small, np.ndarray)
    assert all(
        isinstance(e.target, torch.Tensor) or isinstance(e.spilled, torch.Tensor)
        for e in state.edges.values()
    )
    again = make_tracker(TrackingConfig(kf_flow_px=2.0, spill_dir=str(tmp_path)), seq.intrinsics)
    again.restore(state)
    assert all(isinstance(k.photo.rgb, Spilled) for k in again.kfs[: -again.window])
    assert all(isinstance(e.spilled, Spilled) == (max(k) < n_old) for k, e in again.edges.items())
    assert np.array_equal(again.kfs[0].depth(), mem.kfs[0].depth())
    assert isinstance(again.kfs[0].spilled_prior, Spilled)
    assert all(
        torch.equal(x, y)
        for x, y in zip(again.kfs[0].prior(again.dev), mem.kfs[0].prior(mem.dev), strict=True)
    )


def test_slotted_records_load_pickles_of_this_and_the_dict_version():
    """_Keyframe, _PhotoFrame and _Edge have __slots__ (no __dict__ a record: fewer long-lived
    small objects, issue #11 soak). A resume state holds them pickled: this version's
    pickles round-trip, and one written before __slots__ (state = the instance __dict__,
    as copyreg pickled a plain dataclass; without the fields added since) still loads."""
    import copyreg
    import pickle

    from mcnd.tracking.tracker import _Edge, _Keyframe, _PhotoFrame

    class Old:  # pickles as a pre-__slots__ instance of cls did
        def __init__(self, cls, state):
            self.cls, self.state = cls, state

        def __reduce__(self):
            return copyreg._reconstructor, (self.cls, object, None), self.state

    t, w = torch.arange(6.0).reshape(3, 2), torch.ones(3)
    e = pickle.loads(
        pickle.dumps(Old(_Edge, {"target": t, "weight": w, "loop": True, "rel": None}))
    )
    assert not hasattr(e, "__dict__") and e.loop and e.spilled is None
    assert torch.equal(e.tensors("cpu")[0], t) and torch.equal(e.tensors("cpu")[1], w)
    ph = {"rgb": np.zeros((2, 2, 3), np.uint8), "image": None, "ref": w, "z": w,
          "valid": w > 0, "depth_mm": None, "geo": None}  # fmt: skip
    kf = {"frame_index": 7, "image": None, "depth_small": np.ones((2, 2), np.float32),
          "z_prior": w, "prior_valid": w > 0, "photo": Old(_PhotoFrame, ph), "orb": None,
          "cloud": None, "texture": 0.5}  # fmt: skip
    old = pickle.loads(pickle.dumps(Old(_Keyframe, kf)))
    assert old.frame_index == 7 and old.texture == 0.5 and old.spilled_prior is None
    assert torch.equal(old.prior("cpu")[0], w) and old.photo.spilled_points is None
    new = pickle.loads(pickle.dumps(old))
    assert not hasattr(new, "__dict__") and not hasattr(new.photo, "__dict__")
    assert new.frame_index == 7 and np.array_equal(new.depth_small, old.depth_small)
    assert torch.equal(new.photo.points("cpu")[2], w > 0)
    old.pack(None)  # no spill file: the per-point arrays stay as they are
    assert old.z_prior is not None and old.photo.ref is not None
    try:
        pickle.loads(pickle.dumps(Old(_Edge, {"weight": w})))
    except TypeError as err:
        assert "without target" in str(err)
    else:
        raise AssertionError("a state without a required field loaded")


def test_frame_log_holds_the_frames_in_two_arrays_and_loads_the_old_list():
    """Tracker.frames is a _FrameLog: (ref, rel) a frame as the list of tuples was (append,
    index, negative index, assignment), in two growing arrays (no objects a frame); an
    older resume state's list loads via _FrameLog.of; it pickles as its arrays."""
    import pickle

    from mcnd.agent.memprobe import _records_bytes
    from mcnd.tracking.tracker import _FrameLog

    rng = np.random.default_rng(0)
    frames = [(int(k), rng.normal(size=(4, 4))) for k in rng.integers(0, 9, 300)]
    log = _FrameLog()
    for f in frames:
        log.append(f)
    assert len(log) == 300 and log.ref.dtype == np.int64 and len(log.ref) == 512
    log[5] = (7, frames[6][1])
    frames[5] = (7, frames[6][1])
    for a, b in ((log[-1], frames[-1]), (log[5], frames[5]), (log[0], frames[0])):
        assert a[0] == b[0] and np.array_equal(a[1], b[1])
    for other in (_FrameLog.of(frames), pickle.loads(pickle.dumps(log)), _FrameLog.of(log)):
        assert len(other) == 300
        assert all(np.array_equal(x, y) for x, y in zip(log.arrays(), other.arrays(), strict=True))
    assert len(_FrameLog.of([])) == 0
    assert _records_bytes(log) == 300 * (8 + 128)  # the frames held, not the capacity
    try:
        log[300]
    except IndexError:
        pass
    else:
        raise AssertionError("read past the last frame")


def test_the_keyframe_flow_threshold_scales_with_the_frame_width():
    """tracking.kf_flow_px is in pixels of a 320-wide frame: the same camera motion makes
    a keyframe at any resolution."""
    from mcnd.config import TrackingConfig
    from mcnd.tracking.tracker import make_tracker
    from mcnd.types import Intrinsics

    cfg = TrackingConfig(kf_flow_px=8.0)
    for w, h, px in ((160, 120, 4.0), (320, 240, 8.0), (640, 480, 16.0)):
        intr = Intrinsics(w, h, 0.9 * w, 0.9 * w, w / 2 - 0.5, h / 2 - 0.5)
        assert make_tracker(cfg, intr).kf_flow_px == px, (w, px)


def test_keyframe_png_is_lossless_up_filtered_and_compact():
    """_Png.of (keyframes leaving the window): every row "up"-filtered (libpng's adaptive
    filter choice was most of the encoding time), the images back bit for bit, and a smooth
    rgb / depth pair in fewer bytes than raw."""
    import zlib

    from mcnd.tracking.tracker import _Png

    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:48, 0:64]
    rgb = np.stack([u * 3, v * 4, (u + v) * 2], -1).astype(np.uint8)
    rgb[::7, ::5] = rng.integers(0, 255, (7, 13, 3), dtype=np.uint8)
    depth = (1000 + 10 * u + 5 * v).astype(np.uint16)
    depth[10:14, 20:30] = 0
    for a in (rgb, depth):
        p = _Png.of(a)
        back = p.array()
        assert back.dtype == a.dtype and np.array_equal(back, a)
        assert len(p.data) < a.nbytes
        # the rows' filter bytes: IDAT chunks after the 8-byte signature
        data, i, idat = p.data, 8, b""
        while i < len(data):
            n = int.from_bytes(data[i : i + 4], "big")
            if data[i + 4 : i + 8] == b"IDAT":
                idat += data[i + 8 : i + 8 + n]
            i += 12 + n
        raw = zlib.decompress(idat)
        row = 1 + a.shape[1] * (a.size // (a.shape[0] * a.shape[1])) * a.itemsize
        assert len(raw) == a.shape[0] * row
        assert set(raw[::row]) == {2}, set(raw[::row])  # filter type 2: up


def test_keyframe_rows_grow_in_steps_not_a_copy_each():
    """Tracker.G / z are views of _Rows buffers: a keyframe's row is copied in (torch.cat'ing
    it copied all K rows each keyframe); the rows read as the cat's, bit for bit; writes
    through the view land in the buffer; a whole replacement (the global solve) is copied in."""
    from mcnd.tracking.tracker import Tracker, _Rows

    g = torch.Generator().manual_seed(0)
    rows = [torch.randn(7, dtype=torch.float64, generator=g) for _ in range(200)]
    r, ref, buffers = _Rows(torch.zeros(0, 7, dtype=torch.float64)), torch.zeros(0, 7), set()
    for x in rows:
        r.append(x)
        ref = torch.cat([ref.double(), x[None]])
        buffers.add(r.buf.data_ptr())
        assert torch.equal(r.view(), ref)
    assert len(buffers) == 4 and r.buf.shape[0] == 256  # 64, 128, 192, 256 rows
    r.view()[3] = 0.0
    assert float(r.buf[3].abs().sum()) == 0.0
    ptr, new = r.buf.data_ptr(), torch.randn(30, 7, dtype=torch.float64, generator=g)
    r.set(new)
    assert r.buf.data_ptr() == ptr and torch.equal(r.view(), new) and r.n == 30
    assert isinstance(Tracker.G, property) and isinstance(Tracker.z, property)


def test_edge_keys_hold_one_int_object_a_keyframe():
    """Edge keys (i, j) are made of one shared int a keyframe id (Tracker._key), also when
    restored from a state (whose ints are each their own object): past id 256 a key held 2
    ints of its own for the run (issue #11, long-lived small objects)."""
    from mcnd.tracking.flow import DenseFlow
    from mcnd.tracking.tracker import Tracker, TrackerSnapshot, _Edge
    from mcnd.types import Intrinsics

    tr = Tracker(Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5), DenseFlow())
    a, b = tr._key(1000, int("1001")), tr._key(int("1001"), 1000)
    assert a == (1000, 1001) and a[0] is b[1] and a[1] is b[0]
    snap = tr.snapshot()
    edges = {(int(f"{i}"), int(f"{j}")): _Edge(None, None) for i, j in [(300, 301), (301, 300)]}
    assert isinstance(snap, TrackerSnapshot)
    tr.restore(snap.__class__(**{**snap.__dict__, "edges": edges}))
    (i, j), (k, m) = tr.edges
    assert (i, j) == (300, 301) and i is m and j is k
