"""Loop candidates by appearance (keyframe descriptors) when the drift has put the
estimate past the covisibility search's flow limit; false loops kept out."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mcnd.geometry import se3
from mcnd.tracking.covisibility import rigid_flow
from mcnd.tracking.dba import Camera
from mcnd.tracking.loop import appearance_candidates, keyframe_path, loop_candidates


def _out_and_back(n: int, step: float) -> torch.Tensor:
    """n w2c poses, all looking along +z: out along x (`step` m apart) on z = 0, then back
    on z = -0.5 m; keyframe n - 1 ends next to keyframe 5 (x = 5 step), 0.5 m behind it."""
    half = n // 2
    x = step * np.concatenate([np.arange(half), 5 + (n - 1 - np.arange(half, n)) * 0.9])
    zc = np.where(np.arange(n) < half, 0.0, -0.5)
    G = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    G[:, 0, 3] = -torch.as_tensor(x)
    G[:, 2, 3] = -torch.as_tensor(zc)
    return G


def _yaw(G: torch.Tensor, deg: float) -> torch.Tensor:
    T = se3.exp(torch.tensor([0, 0, 0, 0, np.deg2rad(deg), 0], dtype=torch.float64))
    return T @ G


def test_appearance_finds_the_revisit_the_flow_limit_misses():
    """A path that comes back to keyframe 5 with 0.45 m of drift: at 2 m depth and
    320x240 the predicted flow is far past the 40 px limit, so covisibility proposes
    nothing; the descriptor search does (within the drift's reach and looking the same
    way), and proposes nothing when the revisit looks the other way or is out of reach."""
    n = 120
    G = _out_and_back(n, 0.1)
    G[-1] = G[5].clone()  # it is back at keyframe 5 (same place, same view) ...
    G[-1, 1, 3] -= 0.45  # ... but its estimate is 0.45 m off (vertically)
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (n, 512), dtype=np.int64).astype(np.uint8)
    desc[-1] = np.clip(desc[5].astype(np.int64) + rng.integers(-20, 21, 512), 0, 255)
    path = keyframe_path(G)
    assert 10.5 < path[-1] - path[5] < 12.0  # the reach: 0.32-0.36 m at 3 %, 0.5-0.6 at 5 %
    cam = Camera(300.0, 300.0, 159.5, 119.5)
    v, u = np.mgrid[4:240:8, 4:320:8]
    grid = torch.tensor(np.stack([u.ravel(), v.ravel()], 1), dtype=torch.float64)
    rays = cam.rays(grid)
    z = torch.full((n, len(grid)), 0.5, dtype=torch.float64)  # 2 m depth
    hist = list(range(n - 11))
    cov = rigid_flow(G, z, rays, grid, cam, torch.tensor([5]), torch.tensor([n - 1]), 320, 240)
    assert float(cov.mean_flow[0]) > 60.0  # 0.45 m at 2 m depth, fx 300
    assert loop_candidates(G, z, rays, grid, cam, n - 1, hist, 320, 240, 40.0, 10, 2) == []

    def search(G, drift=0.05, desc=desc):
        found = appearance_candidates(
            lambda ids: desc[ids], G, keyframe_path(G), n - 1, hist, drift, 60.0, 0.0, 10, 2
        )
        return [k for k, _ in found]

    assert search(G)[0] == 5
    assert search(G, drift=0.03) == []  # 0.45 m is beyond 3 % of 11 m
    # the same place seen the other way (a corridor's far wall on the way back): none
    assert search(torch.cat([G[:-1], _yaw(G[-1:], 180.0)])) == []
    # similar-looking but 3 m from its estimate (a repeated texture elsewhere): none
    far = G.clone()
    far[-1, 2, 3] -= 3.0
    assert search(far) == []
    # a keyframe without a descriptor (an older resume state): never proposed
    none = desc.copy()
    none[5] = 128
    assert 5 not in search(G, desc=none)


def _track_with_drift(seq, appearance: int, at: int, shift_m: float):
    """Track `seq`; before frame `at`, move the window's keyframes (and the motion base)
    shift_m m up in the world: the drift of a long loop in one step, past the flow limit
    of the covisibility search. -> (tracker, error of the last frame's position in m,
    against GT aligned at the first frame)."""
    from mcnd.config import TrackingConfig
    from mcnd.tracking.tracker import make_tracker

    frames = [seq.frame(i) for i in range(len(seq))]
    gt = np.stack([f.pose for f in frames])
    # the path of this 30-frame room is short: a reach of 1 m a metre lets the search run
    cfg = TrackingConfig(kf_flow_px=2.0, loop_drift=1.0, loop_appearance=appearance)
    tr = make_tracker(cfg, seq.intrinsics)
    for i, f in enumerate(frames):
        if i == at:
            S = np.eye(4)
            S[1, 3] = shift_m
            k0 = max(0, len(tr.kfs) - tr.window - 1)
            tr.G[k0:] = tr.G[k0:] @ torch.as_tensor(np.linalg.inv(S))
            tr.motion.base = tr.motion.base @ np.linalg.inv(S)
        tr.track(dataclasses.replace(f, pose=None))  # no GT in the tracker
    T = tr.trajectory()
    A = gt[0] @ np.linalg.inv(T[0])
    return tr, float(np.linalg.norm((A @ T[-1])[:3, 3] - gt[-1][:3, 3]))


def test_a_drifted_revisit_is_closed_by_appearance(tiny_scene, one_thread):
    """An out-and-back room with 1 m of injected drift before the way back: the
    covisibility search never sees the start again (its loop edges are small ones among
    the drifted keyframes), the appearance search finds it, ORB + RANSAC measure the
    relative pose, the flow check passes there, and the global solve takes the last
    frame back to within a centimetre of GT (1 m off without)."""
    from mcnd.data import open_sequence

    seq = open_sequence(tiny_scene / "agent1")
    tr0, err0 = _track_with_drift(seq, 0, at=16, shift_m=1.0)
    assert err0 > 0.9 and tr0.stats.appearance_checks == 0
    assert all(d < 0.05 for _, _, d, _ in tr0.stats.loop_log)  # none closes the drift
    tr, err = _track_with_drift(seq, 2, at=16, shift_m=1.0)
    s = tr.stats
    assert s.appearance_loops >= 1 and s.loop_closures >= 1
    assert any(d > 0.9 for _, _, d, _ in s.loop_log)  # the loop edge measured the drift
    assert err < 0.02, err
    # descriptors were made only for keyframes within the drift's reach of a query
    made = [i for i in range(len(tr.kfs)) if not (tr._desc[i] == 128).all()]
    assert 0 < len(made) < len(tr.kfs)
    # the resume state carries them; an older state without them makes them again on use
    snap = tr.snapshot()
    assert snap.desc.shape == (len(tr.kfs), 512)
    tr2 = type(tr)(seq.intrinsics, tr.flow, loop_appearance=2)
    tr2.restore(snap)
    assert np.array_equal(tr2._desc[: len(tr.kfs)], snap.desc)
    tr2.restore(dataclasses.replace(snap, desc=None))
    assert np.array_equal(tr2._descriptors(np.array(made)), snap.desc[made])


def test_a_look_alike_is_proposed_but_never_closed(tiny_scene, one_thread):
    """A new keyframe whose estimate is at the start and whose image looks like the
    start's (its mirror image: the same colours and textures, no rigid motion explains it):
    the appearance search proposes start keyframes, the checks reject every one, no loop
    edge is added and no global solve runs."""
    from mcnd.config import TrackingConfig
    from mcnd.data import open_sequence
    from mcnd.tracking.tracker import make_tracker

    seq = open_sequence(tiny_scene / "agent1")
    cfg = TrackingConfig(kf_flow_px=2.0, loop_drift=1.0)
    tr = make_tracker(cfg, seq.intrinsics)
    n = 14  # the way out only
    for i in range(n):
        tr.track(dataclasses.replace(seq.frame(i), pose=None))
    f0 = seq.frame(0)
    f = dataclasses.replace(
        f0,
        index=n,
        timestamp=n / 30,
        rgb=np.ascontiguousarray(f0.rgb[:, ::-1]),
        depth=np.ascontiguousarray(f0.depth[:, ::-1]),
        pose=None,
    )
    image = tr.flow.prepare(f.rgb)
    z_s, z_ok = tr._grid_inverse_depth(f.depth)
    G = tr.G[0].cpu().numpy().copy()
    G[1, 3] += 0.5  # beyond the flow limit of the start: the covisibility search is out
    kid = tr._add_keyframe(f, image, z_s, z_ok, G, tr._photo_frame(f), tr._small_depth(f.depth))
    edges, solves = dict(tr.edges), tr.stats.global_solves
    assert not tr._close_loops(kid)
    assert tr.stats.appearance_checks >= 1  # proposed and checked ...
    assert tr.stats.appearance_loops == 0 and tr.edges.keys() == edges.keys()  # ... rejected
    assert tr.stats.global_solves == solves
