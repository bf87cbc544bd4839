"""Submaps: new content, blending across a boundary in mesh extraction, the cap."""

from __future__ import annotations

import numpy as np
import torch
from data_fixtures import down_pose
from pipeline_fixtures import two_box_pipeline

from mcnd.agent.pipeline import Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.field.bounds import box_from_list
from mcnd.field.hybrid import SubmapChain
from mcnd.mapping.coverage import Coverage, frame_points, pixel_weights
from mcnd.mapping.losses import sdf_losses
from mcnd.mapping.mapper import adaptive_iters
from mcnd.render.rays import pixel_rays
from mcnd.types import Frame, Intrinsics

INTR = Intrinsics(40, 30, 20.0, 20.0, 19.5, 14.5)


def test_coverage_marks_new_content_and_weights_its_pixels():
    cov = Coverage(0.1)
    depth = np.full((30, 40), 1.0, np.float32)
    pix, pts = frame_points(depth, INTR, down_pose(0, 0, 1), 4)
    assert cov.is_new(pts).all()
    cov.add(pts)
    assert not cov.is_new(pts).any()
    pix2, pts2 = frame_points(depth, INTR, down_pose(0.6, 0, 1), 4)  # half the view is new
    new = cov.is_new(pts2)
    assert 0.2 < new.mean() < 0.8
    w = pixel_weights(depth.shape, pix2, new, 4, gain=3.0)
    assert w.shape == (30 * 40,) and set(np.unique(w)) == {1.0, 4.0}
    u = np.arange(40)[None].repeat(30, 0).reshape(-1)
    assert w[u >= 36].mean() > w[u < 4].mean()  # the side that moved into view


def test_adaptive_iters_grow_with_the_first_loss():
    assert adaptive_iters(10, 30, 1.0, None) == 10  # no level yet
    assert adaptive_iters(10, 30, 1.0, 1.0) == 10
    assert adaptive_iters(10, 30, 2.0, 1.0) == 20
    assert adaptive_iters(10, 30, 9.0, 1.0) == 30  # capped
    assert adaptive_iters(10, None, 9.0, 1.0) == 10  # off


def _fit(field, box, z0: float, steps: int = 150) -> None:
    """Fit a submap's SDF to the floor z = z0 (truncation 0.1 m) inside its box."""
    opt = torch.optim.Adam(field.parameters(), lr=0.01)
    lo, ext = (
        torch.tensor(box.lo, dtype=torch.float32),
        torch.tensor(box.extent, dtype=torch.float32),
    )
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        x = lo + torch.rand(3072, 3, generator=g) * ext
        x[:2048, 2] = z0 + 0.12 * torch.randn(2048, generator=g)
        target = ((x[:, 2] - z0) / 0.1).clamp(-1, 1)
        loss = ((field.sdf(box.normalize(x)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_mesh_across_a_submap_boundary_has_one_surface(one_thread):
    """Two overlapping submaps that disagree by 2 cm about a floor: the blended mesh has one
    sheet through the overlap (no double floor) and no hole; the two meshes side by side
    (what a per-submap extraction without blending would give) have two."""
    torch.manual_seed(0)
    cfg = load_config(
        "cpu",
        overrides=[
            "field.hash_finest_m=0.02",
            "field.submap_overlap_m=0.6",
            "mapping.mesh_voxel_m=0.02",
        ],
    )
    pipe = Pipeline.from_config(cfg, INTR, make_pose_source(cfg, INTR, True))
    a = pipe.chain.add(box_from_list([0.0, -0.5, -0.3, 1.6, 0.5, 0.5]))
    b = pipe.chain.add(box_from_list([1.0, -0.5, -0.3, 2.6, 0.5, 0.5]))
    _fit(pipe.chain.fields[a], pipe.chain.boxes[a], 0.0)
    _fit(pipe.chain.fields[b], pipe.chain.boxes[b], 0.02)
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 128, np.uint8)
    for i, x in enumerate(np.arange(0.2, 2.5, 0.3)):
        pipe.store.add(i, Frame(i, i / 30, rgb, depth, down_pose(x, 0, 1)), down_pose(x, 0, 1))
    mesh = pipe.extract_mesh()
    v = mesh.vertices
    band = (v[:, 0] > 0.9) & (v[:, 0] < 1.7) & (np.abs(v[:, 1]) < 0.4)  # the overlap and beyond
    assert band.sum() > 500
    cells = np.floor(v[band, :2] / 0.04).astype(int)
    z = v[band, 2]
    spread = [np.ptp(z[(cells == c).all(1)]) for c in np.unique(cells, axis=0)]
    assert np.percentile(spread, 95) < 0.01  # one sheet: every 4 cm cell within 1 cm
    # no hole: every 4 cm cell of the band holds mesh vertices
    xs, ys = np.arange(0.9, 1.7, 0.04), np.arange(-0.4, 0.4, 0.04)
    occupied = {tuple(c) for c in np.floor(v[band, :2] / 0.04).astype(int)}
    want = {
        (int(np.floor(x / 0.04 + 1e-9)), int(np.floor(y / 0.04 + 1e-9))) for x in xs for y in ys
    }
    assert len(want - occupied) <= 0.02 * len(want)
    # without blending, the submaps' own surfaces overlap as two floors 2 cm apart
    from mcnd.mesh.extract import extract_mesh

    views = pipe._views()
    two = [
        extract_mesh(
            lambda p, k=k: pipe.chain.query(p, k, with_color=False).sdf,
            None,
            pipe.chain.boxes[k],
            0.02,
            views,
        ).vertices
        for k in (a, b)
    ]
    both = np.concatenate(two)
    inside = (both[:, 0] > 1.1) & (both[:, 0] < 1.5) & (np.abs(both[:, 1]) < 0.4)
    zz, cc = both[inside, 2], np.floor(both[inside, :2] / 0.04).astype(int)
    spread2 = [np.ptp(zz[(cc == c).all(1)]) for c in np.unique(cc, axis=0)]
    assert np.median(spread2) > 0.015


def test_submap_cap_warns_once_and_stops_adding(caplog, one_thread):
    cfg = load_config(
        "cpu",
        overrides=[
            "field.submap_half_extent_m=0.3",
            "field.submap_max_extent_m=1.0",
            "field.max_submaps=2",
            "mapping.first_iters=1",
            "mapping.iters=1",
            "mapping.rays=32",
        ],
    )
    pipe = Pipeline.from_config(cfg, INTR, make_pose_source(cfg, INTR, True))
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 128, np.uint8)
    with caplog.at_level("WARNING", logger="mcnd.pipeline"):
        for i in range(8):
            T = down_pose(0.8 * i, 0, 1)
            pipe.step(Frame(i, i / 30, rgb, depth, T))
    assert len(pipe.chain) == 2 and pipe.capped
    warns = [r for r in caplog.records if "cap" in r.getMessage()]
    assert len(warns) == 1 and "field.max_submaps=2" in warns[0].getMessage()
    assert pipe.report()["submaps_capped"] is True


def _local_pipe(local: bool) -> Pipeline:
    return two_box_pipeline(
        f"mapping.train_local={'true' if local else 'false'}", "mapping.max_iters_factor=1"
    )


def test_local_mapping_trains_only_the_submaps_the_frame_sees(one_thread):
    """A frame over box 0: with train_local, box 1's parameters stay exactly as they were and
    only the keyframes over box 0 are sampled; without it, box 1 is trained too (so the
    test can fail)."""
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 200, np.uint8)
    T = down_pose(0.1, 0, 1)
    for local, box1_moves in ((True, False), (False, True)):
        torch.manual_seed(0)
        pipe = _local_pipe(local)
        assert pipe.store.slots_seeing([(pipe.chain.boxes[0].lo, pipe.chain.boxes[0].hi)]) == [0, 1]
        assert pipe.mapper.observed_submaps(Frame(9, 0.3, rgb, depth, T), T) == [0]
        before = [p.detach().clone() for p in pipe.chain.fields[1].parameters()]
        before0 = [p.detach().clone() for p in pipe.chain.fields[0].parameters()]
        pipe.mapper.map(Frame(9, 0.3, rgb, depth, T), T, iters=3)
        moved1 = not all(
            torch.equal(a, b)
            for a, b in zip(before, pipe.chain.fields[1].parameters(), strict=True)
        )
        moved0 = not all(
            torch.equal(a, b)
            for a, b in zip(before0, pipe.chain.fields[0].parameters(), strict=True)
        )
        assert moved0
        assert moved1 == box1_moves, f"train_local={local}"


def test_pipeline_trims_its_heap_every_n_frames_and_records_the_rss(one_thread):
    """mapping.heap_trim_every: the SLAM loop's own trims (the daemon reads last_trim for
    status.json's rss_trimmed_mb instead of trimming every report period)."""
    cfg = load_config(
        "cpu",
        overrides=["mapping.first_iters=1", "mapping.iters=1", "mapping.rays=32",
                   "mapping.heap_trim_every=3"],
    )  # fmt: skip
    pipe = Pipeline.from_config(cfg, INTR, make_pose_source(cfg, INTR, True))
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 128, np.uint8)
    stamps = []
    for i in range(7):
        pipe.step(Frame(i, i / 30, rgb, depth, down_pose(0.01 * i, 0, 1)))
        stamps.append(pipe.last_trim)
    assert stamps[:2] == [None, None] and stamps[2] is not None
    assert stamps[3] == stamps[4] == stamps[2] and stamps[5][0] > stamps[2][0]
    assert stamps[5][1] > 10  # MB
    # with each trim, the data in use by kind (memprobe.data_bytes) and glibc's heap in use
    d = pipe.last_trim_data
    assert d["malloc_used"] > 1e6 and d["data"]["keyframes"] == pipe.store.nbytes() > 0
    assert d["data"]["map"] == pipe.map_bytes() and d["data"]["optimiser"] > 0
    assert d["data"]["records"] > 0 and "loops" not in d["data"]  # (a GT pose source: tracker 0)
    assert 1 < d["rss_anon"] < stamps[5][1]  # MB: the RSS less its code and library pages


def test_chain_query_within_consults_only_those_submaps(one_thread):
    """Two boxes overlapping by a seam (x in [0.8, 1.0]): `within=[0]` leaves a point in box 1
    alone free (sdf 1, rgb 0), gives a seam point box 0's own value (the full query blends
    both there, so the test can fail) and changes nothing inside box 0 alone."""
    torch.manual_seed(0)
    pipe = two_box_pipeline()
    chain = pipe.chain
    chain.replace_box(1, box_from_list([0.8, -1.0, -0.3, 3.0, 1.0, 1.5]))
    x = torch.tensor([[0.0, 0.1, 0.5], [0.9, 0.1, 0.5], [2.0, 0.1, 0.5]])
    with torch.no_grad():
        full = chain.query(x)
        mine = chain.query(x, within=[0])
        own0 = chain.query(x, submap=0)
        none = chain.query(x, within=[])
    assert torch.equal(mine.sdf[0], full.sdf[0]) and torch.equal(mine.rgb[0], full.rgb[0])
    assert torch.allclose(mine.sdf[1], own0.sdf[1]) and torch.allclose(mine.rgb[1], own0.rgb[1])
    assert not torch.allclose(full.sdf[1], own0.sdf[1])
    assert mine.sdf[2] == 1 and torch.all(mine.rgb[2] == 0)
    assert full.sdf[2] != 1
    assert torch.all(none.sdf == 1) and torch.all(none.rgb == 0)


def test_local_keyframe_rays_meet_the_trained_submaps(one_thread):
    """A keyframe at x = 0.5 (inside box 0) sees x in [-0.5, 1.5] at 1 m: every ray crosses
    box 0, three quarters end in it (x <= 1). The rays drawn for training box 0 are flagged `ends`
    exactly where their surface lies in it (some are not: the test can fail); for box 1
    (x >= 3), which none of them reaches, none is drawn."""
    pipe = two_box_pipeline()
    T = down_pose(0.5, 0, 1)
    depth = np.full((30, 40), 1.0, np.float32)
    pipe.store.add(4, Frame(4, 4 / 30, np.full((30, 40, 3), 128, np.uint8), depth, T), T)
    slot = pipe.store.slot_of(4)
    poses = pipe.store.poses_tensor()
    b0, b1 = pipe.chain.boxes[0], pipe.chain.boxes[1]
    m = pipe.mapper
    s, ends = m._rays_through(200, [slot], poses, [b0])
    assert len(s.slot) == 200
    o, d = pixel_rays(s.uv, m.K, poses[s.slot])
    p = (o + s.depth[:, None] * d).numpy()
    inside = np.all((p >= b0.lo) & (p <= b0.hi), 1)
    assert np.array_equal(ends.numpy(), inside)
    assert inside.any() and not inside.all()
    s1, e1 = m._rays_through(200, [slot], poses, [b1])
    assert len(s1.slot) == 0 and len(e1) == 0


def test_rays_that_only_pass_supervise_free_space_alone():
    """sdf_losses / mapping_loss with surface False: the band terms, colour and depth leave
    the ray out, the free-space term keeps it."""
    t = torch.linspace(0.1, 1.1, 21)[None].repeat(2, 1)
    depth = torch.tensor([1.0, 1.0])
    sdf = torch.full((2, 21), 0.3)
    both = sdf_losses(sdf, t, depth, 0.1)
    first = sdf_losses(sdf[:1], t[:1], depth[:1], 0.1)
    only = sdf_losses(sdf, t, depth, 0.1, torch.tensor([True, False]))
    assert torch.allclose(only[0], first[0]) and torch.allclose(only[1], first[1])
    assert torch.allclose(only[2], both[2])
    none = sdf_losses(sdf, t, depth, 0.1, torch.tensor([False, False]))
    assert none[0] == 0 and none[1] == 0 and torch.allclose(none[2], both[2])


def test_own_map_is_unchanged_by_peer_fields_and_global_rng_draws(one_thread):
    """Two runs of the same frames from the same seed give a bit-identical map though one
    builds a peer's chain (as Daemon._fuse does when its weights arrive) and draws torch's
    global RNG between its map() calls, then starts a submap: the mapper's jitter and ray
    picks draw its own generator, a field's initialisation one seeded with its index."""
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 200, np.uint8)
    states = []
    for burn in (False, True):
        torch.manual_seed(0)
        pipe = two_box_pipeline()
        peer = two_box_pipeline().chain.state()
        for i, x in enumerate([0.1, 4.1]):
            if burn:
                SubmapChain(pipe.chain.cfg).load_state(peer)
                torch.rand(1000)
            if i == 1:  # a submap started after them
                pipe.chain.add(box_from_list([7.0, -1.0, -0.3, 9.0, 1.0, 1.5]))
            T = down_pose(x, 0, 1)
            pipe.mapper.map(Frame(9 + i, 0.3 + i / 30, rgb, depth, T), T, iters=3)
        states.append(pipe.chain.state())
    a, b = states
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
