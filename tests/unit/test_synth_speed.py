"""mcnd synth's camera speed and room size options."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.data.synth import SynthSpec, agent_trajectories, build_scene, motion_steps
from mcnd.errors import InputError


@pytest.mark.parametrize("speed", [0.5, 3.0, 5.0])
def test_speed_sets_the_mean_travel_a_frame(speed):
    spec = SynthSpec(agents=1, frames=120, width=32, height=24, room_m=(7.0, 5.6), speed_cm=speed)
    scene = build_scene(spec)
    (P,) = agent_trajectories(scene, spec)
    dt, _ = motion_steps(P)
    assert abs(dt.mean() * 100 / speed - 1) < 0.03
    lo, hi = scene.bounds()
    assert np.all(P[:, :2, 3] > lo[:2] + 0.3) and np.all(P[:, :2, 3] < hi[:2] - 0.3)


def test_room_size_is_the_scene_extent():
    for size in [(4.0, 3.2), (10.0, 8.0, 2.8)]:
        lo, hi = build_scene(SynthSpec(agents=1, room_m=size)).bounds()
        ext = hi - lo
        assert abs(ext[0] - size[0]) < 0.5 and abs(ext[1] - size[1]) < 0.5  # walls' thickness
        if len(size) == 3:
            assert abs(ext[2] - size[2]) < 0.5


def test_bad_speed_or_room_is_input_error():
    with pytest.raises(InputError, match="--speed"):
        SynthSpec(speed_cm=50).validate()
    with pytest.raises(InputError, match="--speed"):
        SynthSpec(speed_cm=2, path="loop").validate()
    with pytest.raises(InputError, match="--room"):
        SynthSpec(room_m=(20.0, 5.0)).validate()
    with pytest.raises(InputError, match="--room"):
        SynthSpec(scene="corridor", room_m=(5.0, 5.0)).validate()


def test_cli_synth_speed_and_room(tmp_path, capsys):
    from cli.main import main

    out = tmp_path / "s"
    args = ["synth", str(out), "--agents", "1", "--frames", "10", "--size", "32x24"]
    assert main([*args, "--room", "6x5", "--speed", "3"]) == 0
    assert "mean 3.0" in capsys.readouterr().out
    assert main([*args, "--room", "6xfive"]) == 2
    assert "--room" in capsys.readouterr().err
