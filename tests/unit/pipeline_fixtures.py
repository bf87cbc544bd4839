"""A tiny mapping pipeline for the submap tests: two boxes 4 m apart along x, two
stored keyframes over each (40x30 frames, flat depth 1 m, grey), GT pose source."""

from __future__ import annotations

import numpy as np
from data_fixtures import down_pose

from mcnd.agent.pipeline import Pipeline, make_pose_source
from mcnd.config import load_config
from mcnd.field.bounds import box_from_list
from mcnd.types import Frame, Intrinsics

INTR = Intrinsics(40, 30, 20.0, 20.0, 19.5, 14.5)


def two_box_pipeline(*overrides: str) -> Pipeline:
    """The cpu preset at 64 rays (the final refinement's too) plus overrides; keyframes 0, 1
    over box 0, 2, 3 over box 1."""
    cfg = load_config("cpu", overrides=["mapping.rays=64", "mapping.final_rays=0", *overrides])
    pipe = Pipeline.from_config(cfg, INTR, make_pose_source(cfg, INTR, True))
    pipe.chain.add(box_from_list([-1.0, -1.0, -0.3, 1.0, 1.0, 1.5]))
    pipe.chain.add(box_from_list([3.0, -1.0, -0.3, 5.0, 1.0, 1.5]))
    depth = np.full((30, 40), 1.0, np.float32)
    rgb = np.full((30, 40, 3), 128, np.uint8)
    for i, x in enumerate([0.0, 0.3, 4.0, 4.3]):  # two keyframes over each box
        T = down_pose(x, 0, 1)
        pipe.store.add(i, Frame(i, i / 30, rgb, depth, T), T)
    return pipe
