"""Live fuzzing of a running daemon over real zenoh on loopback.

One `mcnd start` (tracking, no GT poses, paced at 1 frame/s so the attack
overlaps SLAM) is sent every kind of malformed traffic of tests/fuzzer.py
from a stranger (agent 9), the issue's 750 "chunk 0 of 65535" frames, keys
that are no mcnd key and absurd weights queries. The daemon must stay up,
count every drop by reason in peers/agent9.json (and the nameless ones in
summary.json), keep its memory bounded, log a bounded number of lines, and
produce the same trajectory as `mcnd run` of the same sequence (whose frame
7 has a truncated depth PNG: both skip it with one warning and go on).
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from mcnd.agent.pipeline import rss_mb
from tests.fuzzer import BAD_QUERIES, Fuzzer, expected_counts
from tests.integration.netutil import free_ports, wait_for
from tests.integration.test_daemons import CHEAP, MCND, ROOT, log_tail, read_json, start

pytestmark = pytest.mark.timeout(400)


def test_fuzzed_daemon_stays_up_counts_drops_and_keeps_its_result(synth_scene, tmp_path):
    from mcnd.eval.trajectory import read_trajectory
    from mcnd.net.session import open_session
    from protocol import keys

    src = synth_scene(agents=2, frames=16, width=160, height=120)
    data = tmp_path / "data"  # with a depth PNG cut short at frame 7: skipped by both runs
    shutil.copytree(src / "agent1", data / "agent1")
    bad = data / "agent1" / "results" / "depth000007.png"
    bad.write_bytes(bad.read_bytes()[:300])
    run = tmp_path / "run"
    run.mkdir()
    (port,) = free_ports(1)
    ep = f"tcp/127.0.0.1:{port}"
    extra = ["--linger", "120", "--set", "agent.fps=1"]
    proc = start(1, data, run, ep, [], extra)
    d = run / "agent1"
    fz = Fuzzer("default", target=1, src=9, seed=0)
    cases = list(fz.cases(1500)) + [fz.case("huge_chunk_count") for _ in range(750)]
    try:
        with open_session(connect=[ep]) as t:
            wait_for(lambda: t.tokens("mcnd/default/1/alive"), 60, "agent 1's token")
            st = wait_for(
                lambda: (s := read_json(d / "status.json")) and s["state"] == "running" and s,
                60,
                "SLAM to start",
            )
            rss0 = rss_mb(st["pid"])
            t0 = time.monotonic()
            for c in cases:
                t.put(c.key, c.payload, c.attachment, channel="desc")
            for k in fz.bad_keys():
                t.put(k, b"junk", None, channel="desc")
            for q in BAD_QUERIES:
                assert list(t.request(keys.weights_key("default", 1), q, timeout_s=10)) == []
            fuzz_s = time.monotonic() - t0
            state = read_json(d / "status.json")["state"]
            assert state == "running"  # the attack came while SLAM ran
        want = expected_counts(cases)

        def counted():
            rec = read_json(d / "peers" / "agent9.json")
            return rec and all(rec["dropped"].get(r, 0) == n for r, n in want.items()) and rec

        rec = wait_for(counted, 60, "agent 1 to count every dropped message")
        rss1 = rss_mb(st["pid"])
        assert proc.poll() is None, log_tail(run, 1)
        summary = wait_for(
            lambda: (
                (s := read_json(d / "peers" / "summary.json"))
                and s["dropped_unknown"].get("key", 0) == len(BAD_QUERIES) + len(fz.bad_keys())
                and s
            ),
            30,
            "the nameless drops",
        )
        wait_for(lambda: read_json(d / "status.json")["state"] == "lingering", 200, "SLAM to end")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, log_tail(run, 1)
    finally:
        if proc.poll() is None:
            proc.kill()
    n_valid = sum(c.kind == "valid" for c in cases)
    assert rec["msgs"] == {"kf_desc": n_valid} and rec["keyframes"] == 2
    never = sum(c.kind == "never_finished" for c in cases)
    assert rec["dropped"].get("evicted", 0) + rec["dropped"].get("expired", 0) >= never - 8
    # memory: the old reassembly grew by ~390 MB for the 750 huge-count frames alone
    assert rss1 - rss0 < 150, (rss0, rss1)
    log = (run / "agent1.log").read_text()
    drop_lines = [l for l in log.splitlines() if "dropped" in l and "bad message" in l]
    assert 1 <= len(drop_lines) <= 12, drop_lines[:20]
    # SLAM went on as if nothing happened: the same trajectory as `mcnd run`
    ref = tmp_path / "ref"
    r = subprocess.run(
        MCND + ["run", "--data", str(data / "agent1"), "--out", str(ref), "--quiet"] + CHEAP,
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    got = np.loadtxt(d / "traj.txt", ndmin=2)
    ref_traj = np.loadtxt(ref / "traj.txt", ndmin=2)
    assert got.shape == ref_traj.shape == (15, 8)
    skips = [l for l in log.splitlines() if "skipped" in l]
    assert len(skips) == 1 and "frame 7: skipped" in skips[0] and str(bad) in skips[0]
    # the daemon maps in its own frame (first camera at the origin), mcnd run from the
    # first GT pose: compare the trajectories relative to their first pose
    own, ref_t = read_trajectory(d / "traj.txt"), read_trajectory(ref / "traj.txt")
    rel = np.linalg.inv(ref_t.poses[0]) @ ref_t.poses
    np.testing.assert_allclose(own.timestamps, ref_t.timestamps, atol=1e-6)
    np.testing.assert_allclose(own.poses, rel, atol=1e-4)
    print(
        f"fuzzed {len(cases)} puts + {len(BAD_QUERIES)} queries in {fuzz_s:.1f} s"
        f" (daemon {state}); RSS {rss0:.0f} -> {rss1:.0f} MB; {len(drop_lines)} drop lines;"
        f" dropped {rec['dropped']}; nameless {summary['dropped_unknown']}"
    )
