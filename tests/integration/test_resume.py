"""A daemon killed with SIGKILL mid-sequence and started again with the same command line
plus --resume goes on from its last resume state: it does not redo the frames before it,
finishes with a trajectory of every frame and exits 0; its field versions continue above
every version it offered before the crash."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest

from tests.integration.netutil import free_ports, wait_for
from tests.integration.test_daemons import CHEAP, MCND, ROOT, read_json

pytestmark = pytest.mark.timeout(300)


def _saved_frame(state_pt) -> int:
    """The next frame of the resume state at state_pt (0 while none is written)."""
    from mcnd.agent.checkpoint import load_state

    try:
        return load_state(state_pt)["next_frame"]
    except Exception:  # not written yet
        return 0


def _kill9_after(cmd: list[str], state_pt, min_frame: int, log_path) -> int:
    """Run cmd, SIGKILL it once its resume state is past min_frame; returns that frame."""
    with open(log_path, "w") as log:
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_for(
                lambda: _saved_frame(state_pt) >= min_frame,
                200,
                f"a resume state past frame {min_frame}",
            )
            os.kill(p.pid, signal.SIGKILL)
            assert p.wait(timeout=30) == -signal.SIGKILL
        finally:
            if p.poll() is None:
                p.kill()
    return _saved_frame(state_pt)


def test_kill9_then_resume_finishes_the_sequence(tiny_scene, tmp_path):
    from mcnd.data import open_sequence

    run = tmp_path / "run"
    run.mkdir()
    (port,) = free_ports(1)
    cmd = MCND + ["start", "--agent", "1", "--data", str(tiny_scene / "agent1"), "--out", str(run)]
    cmd += ["--listen", f"tcp/127.0.0.1:{port}", "--linger", "0"] + CHEAP
    cmd += ["--set", "agent.resume_every_s=0.01", "--set", "agent.fps=8"]
    state_pt = run / "agent1" / "resume" / "state.pt"
    n_frames = len(open_sequence(tiny_scene / "agent1"))

    done_before = _kill9_after(cmd, state_pt, 6, run / "first.log")
    assert 6 <= done_before < n_frames  # killed mid-sequence
    issued = json.loads((run / "agent1" / "resume" / "issued.json").read_text())
    assert not (run / "agent1" / "traj.txt").exists()
    with open(run / "second.log", "w") as log:
        r = subprocess.run(
            cmd + ["--resume"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, timeout=250
        )
    text = (run / "second.log").read_text()
    assert r.returncode == 0, text[-3000:]
    assert "resumed at frame" in text
    resumed_at = int(text.split("resumed at frame ")[1].split()[0])
    assert resumed_at >= done_before
    traj = (run / "agent1" / "traj.txt").read_text().splitlines()
    assert len([ln for ln in traj if ln and not ln.startswith("#")]) == n_frames
    rep = read_json(run / "agent1" / "report.json")
    assert rep["frames"] == n_frames and rep["keyframes"] >= 2
    assert rep["field_version"] > issued["weights"]  # no version offered before is reused
    assert read_json(run / "agent1" / "status.json")["state"] == "done"


def test_resume_without_a_state_is_one_line_naming_the_file(tiny_scene, tmp_path):
    run = tmp_path / "run"
    (port,) = free_ports(1)
    cmd = MCND + ["start", "--agent", "2", "--data", str(tiny_scene / "agent2"), "--out", str(run)]
    cmd += ["--listen", f"tcp/127.0.0.1:{port}", "--resume"] + CHEAP
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    line = [ln for ln in r.stderr.splitlines() if "state.pt" in ln]
    assert line and str(run / "agent2" / "resume" / "state.pt") in line[0], r.stderr


def test_mcnd_run_kill9_then_resume(tiny_scene, tmp_path):
    """The same for `mcnd run` (one process, no network): kill -9 after a resume state,
    then --resume writes a trajectory of every frame."""
    from mcnd.data import open_sequence

    out = tmp_path / "run"
    cmd = MCND + ["run", "--data", str(tiny_scene / "agent1"), "--out", str(out), "--quiet"]
    cmd += CHEAP + ["--set", "agent.resume_every_s=0.01", "--set", "mapping.iters=20"]
    state_pt = out / "resume" / "state.pt"
    n_frames = len(open_sequence(tiny_scene / "agent1"))

    done_before = _kill9_after(cmd, state_pt, 4, tmp_path / "first.log")
    assert 4 <= done_before < n_frames and not (out / "traj.txt").exists()
    r = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=250)
    assert r.returncode == 0, r.stderr[-3000:]
    traj = (out / "traj.txt").read_text().splitlines()
    assert len([ln for ln in traj if ln and not ln.startswith("#")]) == n_frames
    assert read_json(out / "report.json")["frames"] == n_frames
