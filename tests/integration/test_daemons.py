"""Real daemons on loopback: two exchange descriptors, poses and weight deltas; three under
`mcnd launch`, one killed with SIGKILL, one stopped with SIGTERM.

Each daemon is a separate `mcnd start` process with explicit endpoints on free
ports and multicast scouting off; tiny synthetic sequences with GT poses and
the cheapest mapping settings keep SLAM quick. Everything polls with a deadline.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.integration.netutil import free_ports, wait_for

pytestmark = pytest.mark.timeout(400)

ROOT = Path(__file__).resolve().parents[2]
MCND = [sys.executable, "-m", "cli.main"]
# the cheapest real SLAM: a tiny field, few mapping iterations and rays
CHEAP = [
    "--preset", "cpu",
    "--set", "mapping.iters=2", "--set", "mapping.first_iters=5", "--set", "mapping.rays=256",
    "--set", "mapping.mesh_voxel_m=0.1", "--set", "field.hash_levels=4",
    "--set", "field.hash_log2_size=12", "--set", "field.hash_color_levels=2",
    "--set", "field.hash_color_log2_size=10", "--set", "field.triplane_channels=4",
    "--set", "agent.weights_period_s=0.5", "--set", "agent.pose_period_s=0.2",
    "--set", "net.report_period_s=0.5", "--set", "net.stats_period_s=0.5",
]  # fmt: skip


def read_json(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def start(k: int, data: Path, run: Path, listen: str, connect: list[str], extra: list[str]):
    cmd = MCND + ["start", "--agent", str(k), "--data", str(data / f"agent{k}"), "--out", str(run)]
    cmd += ["--listen", listen] + sum((["--connect", c] for c in connect), []) + CHEAP + extra
    log = open(run / f"agent{k}.log", "w")  # noqa: SIM115
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def log_tail(run: Path, k: int) -> str:
    p = run / f"agent{k}.log"
    if not p.exists():
        p = run / f"agent{k}" / "daemon.log"
    return p.read_text()[-3000:] if p.exists() else "(no log)"


def inject_garbage(endpoint: str, key: str) -> None:
    """A stranger (agent 9) puts bytes that are no mcnd frame on a daemon's inbox."""
    from mcnd.net.links import CHUNK_HEADER
    from mcnd.net.session import open_session

    with open_session(connect=[endpoint]) as t:
        wait_for(lambda: t.tokens("mcnd/default/1/alive"), 30, "agent 1's token")
        t.put(key, b"\x28\xb5\x2f\xfd not a frame", CHUNK_HEADER.pack(1, 0, 1), channel="desc")
        t.put(key + "x", b"junk", None, channel="desc")  # not even an mcnd key


def test_two_daemons_exchange_descriptors_poses_weights(synth_scene, tmp_path):
    data = synth_scene(agents=2, frames=16, width=160, height=120)
    run = tmp_path / "run"
    run.mkdir()
    p1, p2 = free_ports(2)
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    # agent 1 leaves only after it holds a delta from 2: linger is long, SIGTERM ends it.
    # Both replay at 4 frames/s (a live camera), so each map still moves on after the
    # other has pulled its first snapshot (unpaced, a GT-pose agent maps 16 frames in
    # under a second and its first snapshot can already be its last: no delta to see)
    extra = ["--linger", "60", "--budget", "250kB/s", "--set", "agent.wait_peers=1"]
    extra += ["--set", "agent.fps=4"]
    procs = {
        k: start(k, data, run, ep, [other], extra + gt)
        # agent 1 tracks (its window BA moves keyframes: pose updates), agent 2 uses GT poses
        for k, ep, other, gt in ((1, e1, e2, []), (2, e2, e1, ["--gt-poses"]))
    }
    try:

        def exchanged():
            for a, b in ((1, 2), (2, 1)):
                st = read_json(run / f"agent{b}" / "status.json")
                rec = read_json(run / f"agent{a}" / "peers" / f"agent{b}.json")
                if not st or not rec or st["state"] not in ("lingering",):
                    return False
                if rec["keyframes"] != st["keyframes"] or rec["weights_updates"] < 2:
                    return False  # a full snapshot, then at least one delta that moved on
                if rec["weights_version"] != st["map_version"]:
                    return False
                if b == 1 and rec["pose_version"] < 1:
                    return False
            return True

        for k, p in procs.items():
            assert p.poll() is None, log_tail(run, k)
        inject_garbage(e1, "mcnd/default/9/to/1/desc")
        wait_for(exchanged, 200, "both agents to hold the other's keyframes and a weight delta")
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for k, p in procs.items():
            assert p.wait(timeout=60) == 0, log_tail(run, k)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()

    for a, b in ((1, 2), (2, 1)):
        d = run / f"agent{a}"
        rec = read_json(d / "peers" / f"agent{b}.json")
        st = read_json(run / f"agent{b}" / "status.json")
        assert st["state"] == "done" and rec["hello"]["agent"] == b
        assert rec["bad_msgs"] == 0
        assert rec["msgs"]["weights_full"] >= 1 and rec["msgs"]["weights_delta"] >= 1
        assert rec["descriptor_bytes"] <= 1024 and rec["descriptor_method"].startswith("vlad")
        # the poses received are the sender's keyframe poses (GT here), as it wrote them
        kf_traj = np.loadtxt(run / f"agent{b}" / "kf_traj.txt", ndmin=2)
        got = np.array(
            [
                np.array(rec["kf_poses"][str(int(k))])[:3, 3]
                for k in sorted(map(int, rec["kf_poses"]))
            ]
        )
        assert got.shape[0] == kf_traj.shape[0]
        np.testing.assert_allclose(got, kf_traj[:, 1:4], atol=1e-4)
        links = read_json(d / "links.json")
        assert links["final"] is True
        l = links["links"][str(b)]
        for ch in ("control", "desc", "weights"):
            assert l["channels"][ch]["sent_msgs"] > 0, (a, ch, l["channels"])
        assert l["budget_Bps"] == 250_000
        # what a sent, b counted (a query may be in flight when they stop)
        other = read_json(run / f"agent{b}" / "links.json")["links"][str(a)]
        assert 0.9 * l["sent_bytes"] <= other["recv_bytes"] <= l["sent_bytes"]
        arrays = np.load(d / "peers" / f"agent{b}_weights.npz")
        assert int(arrays["version"]) >= 1 and len(arrays.files) > 1

    # the garbage was counted and dropped; the daemon went on
    stranger = read_json(run / "agent1" / "peers" / "agent9.json")
    assert stranger["bad_msgs"] == 1 and stranger["keyframes"] == 0

    # mcnd report renders the run: tables and one plot per directed link
    r = subprocess.run(MCND + ["report", str(run)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "link 1 -> 2" in r.stdout and "link 2 -> 1" in r.stdout
    assert (run / "plots" / "link_1_to_2.png").stat().st_size > 0
    rep = read_json(run / "link_report.json")
    assert all(l["within_budget"] for l in rep["links"])


def test_launch_three_kill9_and_sigterm(synth_scene, tmp_path):
    data = synth_scene(agents=3, frames=16, width=160, height=120)
    run = tmp_path / "run"
    cmd = MCND + ["launch", "--agents", "3", "--data", str(data), "--out", str(run)]
    cmd += ["--budget", "200kB/s", "--linger", "20", "--gt-poses"] + CHEAP
    out = open(tmp_path / "launch.out", "w")  # noqa: SIM115
    launch = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)

    def status(k):
        return read_json(run / f"agent{k}" / "status.json")

    def all_met():
        for a in (1, 2, 3):
            for b in (1, 2, 3):
                if a != b:
                    rec = read_json(run / f"agent{a}" / "peers" / f"agent{b}.json")
                    if not rec or rec["keyframes"] < 1 or not rec["hello"]:
                        return False
        return True

    try:
        wait_for(all_met, 240, "three agents to exchange keyframe descriptors")
        # mcnd status sees the three of them and their link stats
        r = subprocess.run(
            MCND + ["status", "--run", str(run), "--json", "--timeout", "10"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        live = {a["agent"]: a for a in json.loads(r.stdout)}
        assert sorted(live) == [1, 2, 3], r.stdout
        assert all(len(a["links"]) == 2 for a in live.values()), r.stdout
        pid3 = status(3)["pid"]
        os.kill(pid3, signal.SIGKILL)
        # the others notice within a lease and go on
        wait_for(
            lambda: all(
                (r := read_json(run / f"agent{a}" / "peers" / "agent3.json")) and not r["live"]
                for a in (1, 2)
            ),
            30,
            "agents 1 and 2 to see agent 3 leave",
        )
        # agent 2 is stopped with SIGTERM while it lingers (serving its peers after its
        # sequence); agent 1 is left to finish on its own

        def agent2_lingers():
            st = status(2)
            assert st["state"] not in ("failed", "done"), st
            return st["state"] == "lingering"

        wait_for(agent2_lingers, 200, "agent 2 to finish its sequence")
        os.kill(status(2)["pid"], signal.SIGTERM)
        rc = launch.wait(timeout=200)
    finally:
        if launch.poll() is None:
            launch.send_signal(signal.SIGTERM)
            launch.wait(timeout=60)
        print((tmp_path / "launch.out").read_text())  # shown when the test fails
    text = (tmp_path / "launch.out").read_text()
    assert rc == 1, text  # one daemon died
    assert "agent 3: DIED with exit code -9" in text and str(run / "agent3" / "daemon.log") in text
    assert "agent 1" in text and "1 -> 2" in text  # per-link totals printed
    for k in (1, 2):
        assert status(k)["state"] == "done", text
        assert read_json(run / f"agent{k}" / "links.json")["final"] is True
        assert (run / f"agent{k}" / "traj.txt").exists()
        rec3 = read_json(run / f"agent{k}" / "peers" / "agent3.json")
        assert rec3["leaves"] >= 1
    assert status(1)["frame"] == status(1)["n_frames"]  # agent 1 went on to the end
