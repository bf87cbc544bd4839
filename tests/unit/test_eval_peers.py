"""The classical tracking peer (Open3D RGB-D odometry) follows the synthetic camera."""

from __future__ import annotations

import numpy as np

from mcnd.data import open_sequence
from mcnd.eval.peers import open3d_odometry


def test_open3d_odometry_follows_the_camera(synth_scene):
    scene = synth_scene(agents=1, frames=16, speed_cm=2.0)  # 160x120, ~30 cm of travel
    seq = open_sequence(scene / "agent1")
    frames = [seq.frame(i) for i in range(len(seq))]
    gt = np.stack([f.pose for f in frames])
    poses = open3d_odometry(((f.rgb, f.depth) for f in frames), seq.intrinsics, gt[0])
    assert poses.shape == gt.shape
    np.testing.assert_allclose(poses[0], gt[0])
    # no alignment: the chain starts at the first GT pose. At 30 frames of this path a camera
    # that stood still missed by 16 cm on average, steps chained the wrong way round by
    # 32 cm, the odometry by 0.6 cm
    err = np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1)
    still = np.linalg.norm(gt[:, :3, 3] - gt[0, :3, 3], axis=1)
    assert err.mean() < 0.2 * still.mean(), (err.mean(), still.mean())
