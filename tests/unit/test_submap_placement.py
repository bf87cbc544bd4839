"""Submap box placement along a corridor that runs diagonally in the SLAM frame: new boxes
go into space no box covers (not on top of the older ones), and a revisit starts none."""

from __future__ import annotations

import numpy as np
from data_fixtures import rot_y

from mcnd.agent.pipeline import Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.field.bounds import (
    Box,
    backproject,
    box_from_list,
    clip_to_free,
    nearest_box,
    uncovered,
)
from mcnd.types import Frame, Intrinsics

INTR = Intrinsics(40, 30, 20.0, 20.0, 19.5, 14.5)
AXIS = np.deg2rad(28.0)  # the corridor's axis, turned from the SLAM frame's z in x-z


def _corridor_depth(c2w: np.ndarray, half_width=1.2, half_height=1.4, far=4.0) -> np.ndarray:
    """(30, 40) depth of a straight corridor (walls at +-half_width across AXIS, floor and
    ceiling at y = +-half_height), 0 beyond `far` metres."""
    v, u = np.mgrid[0 : INTR.height, 0 : INTR.width]
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)])
    r = np.einsum("ij,jhw->ihw", c2w[:3, :3], rays)  # world ray whose camera z is 1
    o = c2w[:3, 3]
    across = np.array([np.cos(AXIS), 0.0, -np.sin(AXIS)])
    t = np.full(u.shape, np.inf)
    for normal, c in ((across, half_width), (across, -half_width)):
        dn = np.einsum("i,ihw->hw", normal, r)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (c - normal @ o) / dn
        t = np.where((tt > 0) & (tt < t), tt, t)
    for c in (half_height, -half_height):
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (c - o[1]) / r[1]
        t = np.where((tt > 0) & (tt < t), tt, t)
    return np.where(t <= far, t, 0.0).astype(np.float32)


def _walk(stations: np.ndarray) -> list[np.ndarray]:
    """c2w poses at `stations` metres along the corridor's axis, the view swinging +-35 deg
    about it (so both walls are seen)."""
    ahead = np.array([np.sin(AXIS), 0.0, np.cos(AXIS)])
    poses = []
    for i, s in enumerate(stations):
        T = np.eye(4)
        T[:3, :3] = rot_y(AXIS + np.deg2rad(35.0) * np.sin(0.7 * i))
        T[:3, 3] = s * ahead
        poses.append(T)
    return poses


def test_boxes_along_a_diagonal_corridor_do_not_pile_up(one_thread):
    """20 m out along a corridor turned 28 deg from the frame's axes, then back: every
    surface point lies in some box, on average in at most 1.35 boxes (the old placement,
    which clipped a new box only against the camera's box: 1.8, its boxes stacked 3 deep),
    and the way back starts no box."""
    cfg = load_config(
        "cpu",
        overrides=[
            "field.max_submaps=64",
            "mapping.first_iters=1",
            "mapping.iters=1",
            "mapping.rays=32",
        ],
    )
    pipe = Pipeline.from_config(cfg, INTR, make_pose_source(cfg, INTR, True))
    rgb = np.full((30, 40, 3), 128, np.uint8)
    out = np.arange(0.0, 20.0, 0.25)
    poses = _walk(np.concatenate([out, out[::-1]]))
    depths = [_corridor_depth(T) for T in poses]
    n_out = None
    for i, (T, d) in enumerate(zip(poses, depths, strict=True)):
        pipe.step(Frame(i, i / 30, rgb, d, T))
        if i == len(out) - 1:
            n_out = len(pipe.chain)
    boxes = pipe.chain.boxes
    pts = np.concatenate([backproject(d, INTR, T) for T, d in zip(poses, depths, strict=True)])
    per_point = sum(np.all((pts >= b.lo) & (pts <= b.hi), 1).astype(int) for b in boxes)
    print(
        f"\n{len(boxes)} boxes; boxes a point: mean {per_point.mean():.2f}, max {per_point.max()}"
    )
    assert uncovered(boxes, pts).mean() < 0.01
    assert per_point.mean() <= 1.35
    assert len(boxes) == n_out  # the way back is covered


def test_clip_to_free_cuts_a_new_box_out_of_an_old_one():
    """A box for points just beyond the +x face of an old box, drawn mostly inside it, is cut
    to reach `overlap` into the old box and grown outward to min_extent; it keeps its
    points (or the camera it must hold), and a box that only touches the old one by the
    overlap is left as it is."""
    old = box_from_list([-4, -4, -4, 4, 4, 4])
    pts = np.array([[4.2, 0.0, 1.0], [4.5, 1.0, -2.0], [5.0, -1.0, 3.0]])
    drawn = box_from_list([0.0, -4, -4, 5.5, 4, 4])
    cut = clip_to_free(drawn, [old], pts, overlap=0.6, min_extent=4.0)
    assert cut.lo[0] == 4.0 - 0.6 and cut.hi[0] == 4.0 - 0.6 + 4.0
    np.testing.assert_array_equal(cut.lo[1:], drawn.lo[1:])
    np.testing.assert_array_equal(cut.hi[1:], drawn.hi[1:])
    assert uncovered([cut], pts).sum() == 0
    # a box for a camera that left every box (beyond the +z face) too keeps the camera
    cam = np.array([2.0, 0.0, 4.3])
    wide = box_from_list([-1.0, -4, -4, 5.5, 4, 5])
    assert clip_to_free(wide, [old], pts, 0.6, 4.0).lo[0] == 3.4  # the points' cut
    held = clip_to_free(wide, [old], pts, 0.6, 4.0, hold=cam)
    assert held.contains(cam) and held.lo[2] == 3.4 and held.hi[2] == 3.4 + 4.0
    seam = Box(np.array([3.4, -4.0, -4.0]), np.array([7.4, 4.0, 4.0]))
    same = clip_to_free(seam, [old], pts, overlap=0.6, min_extent=4.0)
    np.testing.assert_array_equal(same.lo, seam.lo)
    np.testing.assert_array_equal(same.hi, seam.hi)


def test_nearest_box_is_the_one_the_points_leave():
    """Points 0.2-0.5 m beyond box 1's +x face: box 1, though box 0 (farther) holds the
    camera that sees them."""
    boxes = [box_from_list([-4, -4, -4, 4, 4, 4]), box_from_list([3.4, -4, -4, 7.4, 4, 4])]
    pts = np.array([[7.6, 0.0, 0.0], [7.9, 1.0, 2.0], [7.7, -1.0, -3.0]])
    assert nearest_box(boxes, pts) == 1
    assert nearest_box(boxes[::-1], pts) == 0
