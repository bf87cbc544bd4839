import json

import numpy as np
import pytest
from data_fixtures import INTR, make_frames, write_replica, write_tum

from mcnd.data import open_sequence
from mcnd.data.split import split_ranges, split_sequence
from mcnd.errors import InputError


def test_split_ranges_overlap_neighbours():
    segs = split_ranges(100, 4, 0.2)
    assert [(s.start, s.stop) for s in segs] == [(0, 30), (20, 55), (45, 80), (70, 100)]
    assert [s.name for s in segs] == ["agent1", "agent2", "agent3", "agent4"]
    for a, b in zip(segs, segs[1:], strict=False):
        assert a.stop - b.start == 10  # 2 x 0.2 x 25 frames shared
    assert [(s.start, s.stop) for s in split_ranges(10, 3, 0.0)] == [(0, 3), (3, 7), (7, 10)]
    assert split_ranges(5, 1, 0.5)[0].stop == 5
    with pytest.raises(InputError, match="--agents"):
        split_ranges(3, 4)
    with pytest.raises(InputError, match="--overlap"):
        split_ranges(10, 2, -0.1)


def test_split_writes_agents_with_gt_and_camera(tmp_path):
    frames = make_frames(10)
    seq = open_sequence(write_replica(tmp_path, frames))
    segs = split_sequence(seq, tmp_path / "out", agents=2, overlap=0.2)
    assert [(s.start, s.stop) for s in segs] == [(0, 6), (4, 10)]
    for s in segs:
        agent = open_sequence(tmp_path / "out" / s.name)
        assert (tmp_path / "out" / s.name / "cam.json").is_file()
        assert len(agent) == len(s) and agent.intrinsics == INTR
        for j, p in enumerate(agent.gt_poses()):
            np.testing.assert_allclose(p, frames[s.start + j].pose, atol=1e-9)
        np.testing.assert_allclose(agent.frame(0).depth, seq.frame(s.start).depth, atol=2 / 6553.5)
    manifest = json.loads((tmp_path / "out" / "split.json").read_text())
    assert manifest["agents"][1] == {"name": "agent2", "start": 4, "stop": 10}
    with pytest.raises(InputError, match="not an empty folder"):
        split_sequence(seq, tmp_path / "out", agents=2)


def test_split_refuses_partial_gt(tmp_path):
    frames = make_frames(4)
    times = np.array([f.timestamp for f in frames[1:]])
    path = write_tum(tmp_path, frames, gt_times=times)
    (path / "cam.json").write_text(
        json.dumps({"width": 32, "height": 24, "fx": 30, "fy": 31, "cx": 15.5, "cy": 11.5})
    )
    seq = open_sequence(path)
    with pytest.raises(InputError, match="1 of 2 frames have no GT pose"):
        split_sequence(seq, tmp_path / "out", agents=2, overlap=0.0)
    # a sequence with no GT at all is written without traj.txt, and reads back pose-free
    (path / "groundtruth.txt").unlink()
    split_sequence(open_sequence(path), tmp_path / "nogt", agents=2, overlap=0.0)
    assert not (tmp_path / "nogt" / "agent1" / "traj.txt").exists()
    assert not open_sequence(tmp_path / "nogt" / "agent2").has_gt_poses
