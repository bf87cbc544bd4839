"""Real daemons on loopback, each tracking from its own frame (no GT pose enters a daemon):
two register into one global frame and only then exchange weights; two in different scenes
never register; three in a chain end in agent 1's frame; three under `mcnd launch`, one
killed with SIGKILL, one stopped with SIGTERM.

Each daemon is a separate `mcnd start` process with explicit endpoints on free
ports and multicast scouting off; tiny synthetic sequences and the cheapest
mapping settings keep SLAM quick. Everything polls with a deadline.
"""

from __future__ import annotations

import json
import os
import re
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
    "--set", "fusion.iters=5", "--set", "fusion.points=256", "--set", "fusion.rays=32",
    "--set", "fusion.own_rays=64", "--set", "fusion.global_mesh_voxel_m=0.08",
]  # fmt: skip


def read_json(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def start(
    k: int,
    data: Path,
    run: Path,
    listen: str,
    connect: list[str],
    extra: list[str],
    prefix: list[str] = (),
    env: dict | None = None,
    log_name: str = "",
):
    """`mcnd start` of agent k as a child process (prefix: e.g. netns.sh exec a), its
    output in run/<log_name or agent<k>.log>."""
    cmd = MCND + ["start", "--agent", str(k), "--data", str(data / f"agent{k}"), "--out", str(run)]
    cmd += ["--listen", listen] + sum((["--connect", c] for c in connect), []) + CHEAP + extra
    log = open(run / (log_name or f"agent{k}.log"), "w")  # noqa: SIM115
    return subprocess.Popen(
        [*prefix, *cmd], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
    )


def pair_registered(run: Path, min_weights: int = 1) -> bool:
    """Agents 1 and 2 each in agent 1's frame ([1, 2]) with at least min_weights weight
    updates from the other."""
    for a, b in ((1, 2), (2, 1)):
        fr = read_json(run / f"agent{a}" / "frames.json")
        rec = read_json(run / f"agent{a}" / "peers" / f"agent{b}.json")
        if not fr or not rec or fr["component"] != [1, 2]:
            return False
        if rec["weights_updates"] < min_weights:
            return False
    return True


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


def gt_T(data: Path, root: int, k: int) -> np.ndarray:
    """GT of agent k's frame -> agent root's frame (each frame: the agent's first camera)."""
    from mcnd.eval.trajectory import read_trajectory

    g = {a: read_trajectory(data / f"agent{a}" / "traj.txt").poses[0] for a in (root, k)}
    return np.linalg.inv(g[root]) @ g[k]


def inject_forged_packets(endpoint: str) -> None:
    """A stranger (agent 9) sends agent 1 a check packet nobody asked for, and one with NaN."""
    import dataclasses

    from mcnd.net.links import CHUNK_HEADER
    from mcnd.net.session import open_session
    from protocol import encode
    from protocol.messages import CheckPacket

    pkt = CheckPacket(
        request_id=1, kf_id=0, width=160, height=120,
        intrinsics=np.array([100.0, 100.0, 80.0, 60.0]), pose=np.eye(4),
        keypoints=np.zeros((20, 2), np.float16),
        points=np.tile(np.array([0, 0, 1000], np.int16), (20, 1)),
        features=np.zeros((20, 64), np.uint8),
        cloud=np.tile(np.array([0, 0, 1000], np.int16), (10, 1)),
        normals=np.tile(np.array([0, 0, -127], np.int8), (10, 1)),
    )  # fmt: skip
    kp = pkt.keypoints.copy()
    kp[0, 0] = np.nan
    nan = dataclasses.replace(pkt, keypoints=kp)
    key = "mcnd/default/9/to/1/loop"
    with open_session(connect=[endpoint]) as t:
        wait_for(lambda: t.tokens("mcnd/default/1/alive"), 30, "agent 1's token")
        for n, m in enumerate((pkt, nan), start=1):
            t.put(key, encode(m, 9, n, validate=False), CHUNK_HEADER.pack(n, 0, 1), channel="loop")


def test_two_daemons_register_from_their_own_frames(synth_scene, tmp_path):
    """Both track from identity; they find the overlap, verify it, hold the same edge, end in
    agent 1's frame (T_12 within 2 cm / 1 degree of GT); weights flow only after that."""
    data = synth_scene(agents=2, frames=30, width=160, height=120)
    run = tmp_path / "run"
    run.mkdir()
    p1, p2 = free_ports(2)
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    extra = ["--linger", "60", "--budget", "250kB/s", "--set", "agent.wait_peers=1"]
    extra += ["--set", "agent.fps=6"]
    view = {1: ["--rrd", str(run / "agent1" / "view.rrd"), "--viewer-images", "5"], 2: []}
    procs = {
        k: start(k, data, run, ep, [other], extra + view[k])
        for k, ep, other in ((1, e1, e2), (2, e2, e1))
    }
    try:

        def registered():
            for b in (1, 2):
                st = read_json(run / f"agent{b}" / "status.json")
                # lingering, or already done: on a loaded machine one agent can finish
                # its linger before the other finishes its sequence
                if not st or st["state"] not in ("lingering", "done"):
                    return False
            return pair_registered(run)

        for k, p in procs.items():
            assert p.poll() is None, log_tail(run, k)
        inject_garbage(e1, "mcnd/default/9/to/1/desc")
        inject_forged_packets(e1)
        wait_for(registered, 240, "both agents in agent 1's frame, with weights from the other")
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for k, p in procs.items():
            assert p.wait(timeout=60) == 0, log_tail(run, k)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()

    frames = {k: read_json(run / f"agent{k}" / "frames.json") for k in (1, 2)}
    for k, fr in frames.items():
        assert fr["root"] == 1 and fr["component"] == [1, 2] and fr["registered"]
        # the agent frame graph's T(agent 2 -> agent 1) against the ground truth
        T12 = np.array(fr["T_to_global_all"]["2"])
        from mcnd.collab.align import rigid_error

        dt, dr = rigid_error(T12, gt_T(data, 1, 2))
        assert dt <= 0.02 and dr <= 1.0, (k, dt, dr, fr["edges"])
        assert all(e["inliers"] >= 12 for e in fr["edges"])
    np.testing.assert_allclose(frames[1]["T_to_global"], np.eye(4), atol=1e-9)
    # both hold the same edges: the same checked measurements (T_ab_check, moved by each
    # end's view of both agents' keyframe poses, which agree once the final poses are
    # sent); each end then refines its own copy with its own field against the other's
    # (consistency.py), a bounded correction kept only when the loss dropped
    key = lambda e: (e["a"], e["kf_a"], e["b"], e["kf_b"])  # noqa: E731
    e1s, e2s = ({key(e): e for e in frames[k]["edges"]} for k in (1, 2))
    assert e1s.keys() == e2s.keys() and e1s
    for k in e1s:
        assert "T_cam" in e1s[k] or "T_cam" in e2s[k]  # the checker's end has it
        chk = [np.array(e.get("T_ab_check", e["T_ab"])) for e in (e1s[k], e2s[k])]
        dt, dr = rigid_error(chk[0], chk[1])
        assert dt <= 0.005 and dr <= 0.3, (k, dt, dr)
        for e, T in zip((e1s[k], e2s[k]), chk, strict=True):
            if e["refined"]:
                r = e["refinement"]
                assert r["delta_cm"] <= 5.0 and r["delta_deg"] <= 2.0
                assert r["loss_after"] < r["loss_before"]
            else:
                np.testing.assert_allclose(e["T_ab"], T, atol=1e-6)
    for a, b in ((1, 2), (2, 1)):
        d = run / f"agent{a}"
        rec = read_json(d / "peers" / f"agent{b}.json")
        st = read_json(d / "status.json")
        assert st["state"] == "done" and rec["bad_msgs"] == 0
        loops = st["loops"]
        assert loops["verified_peers"] == [b] and st["global_frame"]["component"] == [1, 2]
        # weights came only after the pair was verified
        assert rec["msgs"]["weights_full"] >= 1
        assert rec["first_weights_s"] >= loops["verified_s"][str(b)]
        links = read_json(d / "links.json")
        assert links["final"] is True and links["loops"]["accepted"] + loops["results_applied"] >= 1
        l = links["links"][str(b)]
        for ch in ("control", "desc", "loop", "weights"):
            assert l["channels"][ch]["sent_msgs"] > 0, (a, ch, l["channels"])
        assert l["channels"]["loop"]["sent_bytes"] <= 200_000  # loop traffic per direction
        # global_traj.txt: every input frame, in the global frame
        g = np.loadtxt(d / "global_traj.txt", ndmin=2)
        own = np.loadtxt(d / "traj.txt", ndmin=2)
        assert g.shape == own.shape == (30, 8)
        np.testing.assert_allclose(g[:, 0], own[:, 0])
    # stage two: agent 2 (the pair's higher id) bent its keyframes to its edges with agent 1,
    # agent 1 (the fixed side) had nothing to bend to; global_traj.txt is the bent one
    s2 = {k: frames[k]["stage_two"] for k in (1, 2)}
    assert s2[1]["anchors"] == 0 and s2[1]["moved_max_m"] == 0.0
    # (the mean anchor distance may rise: the kernel discounts the anchor that disagrees most)
    assert s2[2]["anchors"] >= 1 and s2[2]["anchor_after_m"] < 0.05
    assert s2[2]["moved_max_m"] <= 0.05  # a bend, not a jump
    # agent 1 never saw a ground-truth pose: its first camera is its origin
    own1 = np.loadtxt(run / "agent1" / "traj.txt", ndmin=2)
    np.testing.assert_allclose(own1[0, 1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-6)
    # the strangers' forged packets were counted and dropped; nothing was applied
    stranger = read_json(run / "agent1" / "peers" / "agent9.json")
    assert stranger["bad_msgs"] >= 2  # the garbage and the NaN packet
    assert read_json(run / "agent1" / "status.json")["loops"]["unsolicited"] == 1
    assert all(9 not in (e["a"], e["b"]) for e in frames[1]["edges"])
    # the global ATE (one alignment for both) is that of registered agents
    pairs = [[str(run / f"agent{k}" / "global_traj.txt"), str(data / f"agent{k}" / "traj.txt")]
             for k in (1, 2)]  # fmt: skip
    ate_json = tmp_path / "ate.json"
    r = subprocess.run(
        MCND + ["eval", "traj", *pairs[0], *pairs[1], "--json", str(ate_json)],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert read_json(ate_json)["global"]["rmse_cm"] <= 3.0, r.stdout

    # fusion: each agent distilled towards the other's field over their overlap (at the
    # latest once SLAM was over: a final round) and wrote the global mesh of both fields
    # (these barely trained fields mesh to almost nothing: tests/e2e/test_merge.py and
    # bench/fusion.py look at its quality)
    for k in (1, 2):
        fu = read_json(run / f"agent{k}" / "fusion.json")
        rounds = [r for r in fu["rounds"] if r["iters"]]
        assert rounds and all(r["region_voxels"] > 0 for r in rounds), fu
        # (that a round pulls two fields together is tests/unit/test_collab_fusion.py's; these
        # barely trained fields may already agree within a millimetre, so only a bound here)
        assert all(
            r["disagreement_after_cm"] <= max(1.2 * r["disagreement_before_cm"], 0.3)
            for r in rounds
        ), fu
        assert (run / f"agent{k}" / "global_mesh.ply").stat().st_size > 0
        # the run's weights budget to the peer was held (held-back replies are counted); it is
        # budget_bytes per submap of the field served (units)
        b = read_json(run / f"agent{k}" / "peers" / "summary.json")["weights_budgets"][str(3 - k)]
        assert b["units"] >= 1 and 0 < b["spent_bytes"] <= b["budget_bytes"] * b["units"], b

    # agent 1's live view (a Rerun recording): its camera in its own and the global frame,
    # its link rates by channel, the inter-agent loop edges
    from rerun.chunk import RrdReader

    ents = {str(c.entity_path) for c in RrdReader(run / "agent1" / "view.rrd").stream().to_chunks()}
    for e in (
        "/agent1/camera",
        "/agent1/trajectory",
        "/agent1/camera/rgb",
        "/agent1/camera_global",
        "/links/1_to_2/desc",
        "/loops/1_2",
    ):
        assert e in ents, (e, sorted(ents))

    # mcnd report renders the run: tables and one plot per directed link
    r = subprocess.run(MCND + ["report", str(run)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "link 1 -> 2" in r.stdout and "link 2 -> 1" in r.stdout
    assert (run / "plots" / "link_1_to_2.png").stat().st_size > 0


def test_two_daemons_in_different_scenes_never_register(synth_scene, tmp_path):
    """A room and a corridor: they check candidates, accept none, and send no weights."""
    room = synth_scene(agents=2, frames=20, width=160, height=120)
    corridor = synth_scene(agents=2, frames=20, width=160, height=120, scene="corridor", seed=5)
    data = tmp_path / "data"
    data.mkdir()
    (data / "agent1").symlink_to(room / "agent1")
    (data / "agent2").symlink_to(corridor / "agent1")
    run = tmp_path / "run"
    run.mkdir()
    p1, p2 = free_ports(2)
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    extra = ["--linger", "6", "--set", "agent.wait_peers=1"]
    procs = {k: start(k, data, run, ep, [o], extra) for k, ep, o in ((1, e1, e2), (2, e2, e1))}
    try:
        for k, p in procs.items():
            assert p.wait(timeout=300) == 0, log_tail(run, k)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for a, b in ((1, 2), (2, 1)):
        d = run / f"agent{a}"
        fr = read_json(d / "frames.json")
        assert fr["component"] == [a] and fr["root"] == a and not fr["registered"]
        assert fr["edges"] == [] and fr["counts"]["accepted"] == 0
        np.testing.assert_allclose(fr["T_to_global"], np.eye(4))
        l = read_json(d / "links.json")["links"][str(b)]
        assert l["channels"]["desc"]["sent_msgs"] > 0
        assert l["channels"].get("weights", {}).get("sent_bytes", 0) == 0
        assert l["channels"].get("weights", {}).get("recv_bytes", 0) == 0
        rec = read_json(d / "peers" / f"agent{b}.json")
        assert rec["weights_updates"] == 0 and rec["first_weights_s"] is None
    checks = sum(read_json(run / f"agent{k}" / "frames.json")["counts"]["checks"] for k in (1, 2))
    assert checks >= 1  # they did look


def test_launch_three_in_a_chain_end_in_agent_1s_frame(synth_scene, tmp_path):
    """1-2 and 2-3 overlap, 1-3 do not: all three end in agent 1's frame; 1 and 3 never
    exchange weights."""
    from mcnd.collab.align import rigid_error

    data = synth_scene(agents=3, frames=24, width=160, height=120, overlap=0.45)
    run = tmp_path / "run"
    cmd = MCND + ["launch", "--agents", "3", "--data", str(data), "--out", str(run)]
    cmd += ["--budget", "250kB/s", "--linger", "60", "--set", "agent.wait_peers=2"] + CHEAP
    out = open(tmp_path / "launch.out", "w")  # noqa: SIM115
    launch = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)

    def chained():
        for k in (1, 2, 3):
            fr = read_json(run / f"agent{k}" / "frames.json")
            st = read_json(run / f"agent{k}" / "status.json")
            if not fr or not st or fr["component"] != [1, 2, 3]:
                return False
            if st["state"] not in ("lingering", "done"):  # done: its linger ran out first
                return False
        return True

    try:
        wait_for(chained, 300, "all three agents in agent 1's frame")
        launch.send_signal(signal.SIGTERM)
        launch.wait(timeout=120)
    finally:
        if launch.poll() is None:
            launch.kill()
        print((tmp_path / "launch.out").read_text())
    for k in (1, 2, 3):
        fr = read_json(run / f"agent{k}" / "frames.json")
        assert fr["root"] == 1
        dt, dr = rigid_error(np.array(fr["T_to_global"]), gt_T(data, 1, k))
        assert dt <= 0.03 and dr <= 1.5, (k, dt, dr)
    # agents 1 and 3 share no view: no edge between them, and no weights
    fr3 = read_json(run / "agent3" / "frames.json")
    assert all({e["a"], e["b"]} != {1, 3} for e in fr3["edges"])
    for a, b in ((1, 3), (3, 1)):
        l = read_json(run / f"agent{a}" / "links.json")["links"][str(b)]
        assert l["channels"].get("weights", {}).get("sent_bytes", 0) == 0
    assert read_json(run / "agent2" / "status.json")["loops"]["verified_peers"] == [1, 3]


def test_launch_three_kill9_and_sigterm(synth_scene, tmp_path):
    data = synth_scene(agents=3, frames=16, width=160, height=120)
    run = tmp_path / "run"
    cmd = MCND + ["launch", "--agents", "3", "--data", str(data), "--out", str(run)]
    cmd += ["--budget", "200kB/s", "--linger", "20"] + CHEAP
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
        # mcnd status sees the three of them and their link stats (asked again while one
        # busy agent has not answered within the query's timeout: a loaded host)
        answers = []

        def three_answer():
            r = subprocess.run(
                MCND + ["status", "--run", str(run), "--json", "--timeout", "10"],
                cwd=ROOT, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert r.returncode == 0, r.stderr
            answers.append(r.stdout)
            return sorted(a["agent"] for a in json.loads(r.stdout)) == [1, 2, 3]

        wait_for(three_answer, 120, "mcnd status to hear from all three agents", interval=1)
        live = {a["agent"]: a for a in json.loads(answers[-1])}
        assert all(len(a["links"]) == 2 for a in live.values()), answers[-1]
        # and its live table: progress, peers and per-link rates of every agent
        watched = []

        def three_in_table():
            r = subprocess.run(
                MCND + ["status", "--run", str(run), "--watch", "--count", "2", "--interval",
                        "1", "--timeout", "5"],
                cwd=ROOT, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert r.returncode == 0, r.stderr
            tables = r.stdout.split("swarm 'default'")[1:]
            assert len(tables) == 2, r.stdout
            watched.append(tables[-1])
            return "3 live agent(s)" in tables[-1]

        wait_for(three_in_table, 120, "mcnd status --watch to show all three agents", interval=1)
        for a in (1, 2, 3):
            assert re.search(rf"\n\s+{a}  (running|lingering) +\d+/\d+", watched[-1]), watched
        assert watched[-1].count("kB/s of 200 kB/s") == 6, watched[-1]  # 3 agents x 2 links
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
