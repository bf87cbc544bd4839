"""mcnd synth's --length (a corridor of a given length, for long runs)."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.data.synth import SynthSpec, agent_trajectories, build_scene, motion_steps
from mcnd.errors import InputError


def test_length_is_the_corridor_extent_and_the_tour_spans_it():
    scenes = {L: build_scene(SynthSpec(agents=1, scene="corridor", corridor_m=L)) for L in (6, 25)}
    for L, scene in scenes.items():
        lo, hi = scene.bounds()
        assert abs((hi - lo)[0] - L) < 0.5  # walls' thickness
        x = scene.tour.pos[:, 0]
        assert x.min() < 1.5 and x.max() > L - 1.5  # end to end
        assert np.all(x > lo[0] + 0.5) and np.all(x < hi[0] - 0.5)
        # one light in each 5 m stretch, all inside the corridor and spread along it
        lx = np.sort(scene.lights[:, 0])
        assert len(lx) == max(2, round(L / 5))
        assert np.all(np.diff(lx) > 0) and lx[0] < L / len(lx) and lx[-1] > L - L / len(lx)
    # furniture and pictures scale with the length
    assert len(scenes[25].triangles) > 2.5 * len(scenes[6].triangles)


def test_long_corridor_loop_within_the_per_frame_bounds():
    spec = SynthSpec(agents=1, frames=2400, width=32, height=24, scene="corridor", path="loop")
    spec = SynthSpec(**{**spec.__dict__, "corridor_m": 22.0})
    (P,) = agent_trajectories(build_scene(spec), spec)
    dt, dr = motion_steps(np.concatenate([P, P[:1]]))
    assert dt.max() <= 0.02 and np.rad2deg(dr.max()) <= 2.0
    assert np.ptp(P[:, 0, 3]) > 22.0 - 3.0
    with pytest.raises(InputError, match="needs at least"):  # twice the 10 m corridor's loop
        short = SynthSpec(**{**spec.__dict__, "frames": 1200})
        agent_trajectories(build_scene(short), short)


def test_bad_length_is_input_error():
    with pytest.raises(InputError, match="--length"):
        SynthSpec(scene="corridor", corridor_m=100.0).validate()
    with pytest.raises(InputError, match="--length"):
        SynthSpec(scene="room", corridor_m=20.0).validate()


def test_cli_synth_length(tmp_path, capsys):
    from cli.main import main

    out = tmp_path / "s"
    args = ["synth", str(out), "--agents", "1", "--frames", "10", "--size", "32x24"]
    assert main([*args, "--scene", "corridor", "--length", "15"]) == 0
    assert "GT mesh" in capsys.readouterr().out
    assert main([*args, "--length", "15"]) == 2  # a room
    assert "--length" in capsys.readouterr().err
