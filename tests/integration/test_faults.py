"""Network faults between two real daemons, each `mcnd start` in its own network
namespace (deployments/faults/netns.sh; the `netns` fixture tears them down, nftables
tables and qdiscs with them, even when a test fails):

- a partition (nftables drop, both ways) longer than the zenoh lease, cut while the
  pair registers: both see the other leave and come back after the heal, and end
  registered with weights from each other (MCND_FAULT_PARTITION_S sets its length;
  make test uses a short one with a short lease);
- a 50 kB/s link (tbf) with a 40 kB/s budget: the kernel's own byte count (tc -s
  qdisc, sampled) stays within the budget in every 5 s window; keyframe descriptors
  and poses all cross while weights wait (deferred) or go coarser (float16);
- 10 % random packet loss (nftables numgen) each way: every loop exchange that was
  started completes (answered, acknowledged), none times out or is abandoned;
- a daemon killed with SIGKILL and started again with --resume (a new zenoh session,
  a new zenoh id), once on a healthy link and once while the link is cut (back before
  the old session's lease ran out): the other keeps one record of it (the new pid in
  its hello, no replays) and both end registered.

Tiny synthetic sequences and test_daemons' cheapest SLAM settings; everything polls
with a deadline.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from tests.integration.netutil import netns_skip_reason, tbf_sent_bytes, wait_for
from tests.integration.test_daemons import log_tail, pair_registered, read_json, start

pytestmark = [pytest.mark.netns, pytest.mark.timeout(300)]

PORT = 7447
# more overlap than tiny_scene's 0.3: registration is not what these tests look at (at
# 0.3 one loaded run in 8 spent its 12 checks at 8-11 of the 12 inliers needed)
OVERLAP = 0.5
SIDES = {1: "a", 2: "b"}


def _need_nft():
    reason = netns_skip_reason(("ip", "tc", "nft"))
    if reason:
        pytest.skip(reason)


def _start(netns, k, data, run, extra, log_name=""):
    ep = {a: f"tcp/{netns.ip(s)}:{PORT}" for a, s in SIDES.items()}
    other = 2 if k == 1 else 1
    return start(
        k, data, run, ep[k], [ep[other]], extra,
        prefix=netns.exec(SIDES[k]), env=netns.env, log_name=log_name,
    )  # fmt: skip


def _start_pair(netns, data, run, extra):
    return {k: _start(netns, k, data, run, extra) for k in (1, 2)}


def _stop(procs, run, timeout=90):
    """SIGTERM both, each must exit 0."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for k, p in procs.items():
        assert p.wait(timeout=timeout) == 0, log_tail(run, k)


def _kill(procs):
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)


def _rec(run, a, b):
    return read_json(run / f"agent{a}" / "peers" / f"agent{b}.json")


def _loops(run, k):
    st = read_json(run / f"agent{k}" / "status.json")
    return st["loops"] if st and "loops" in st else None


def _alive(procs, run):
    for k, p in procs.items():
        assert p.poll() is None, f"agent {k} exited {p.returncode}: {log_tail(run, k)}"
    return True


def test_partition_during_registration_then_heal(synth_scene, netns, tmp_path):
    _need_nft()
    part_s = float(os.environ.get("MCND_FAULT_PARTITION_S", "6"))
    lease = min(10.0, part_s / 3)  # the partition outlasts the lease: transports close
    data = synth_scene(overlap=OVERLAP)
    run = tmp_path / "run"
    run.mkdir()
    # linger as long as the wait below: under the weights budget a reply waits for the
    # sender's SLAM to end, which at load ~20 took longer than a 90 s linger (agent 1 left)
    extra = ["--linger", "180", "--set", "agent.wait_peers=1", "--set", "agent.fps=6"]
    extra += ["--set", f"net.lease_s={lease:g}"]
    procs = _start_pair(netns, data, run, extra)
    try:
        # cut once a registration exchange has begun (agent 1 asked, or was asked)
        def asking():
            _alive(procs, run)
            lp = [_loops(run, k) for k in (1, 2)]
            return all(lp) and sum(l["requests_sent"] for l in lp) >= 1

        wait_for(asking, 120, "a loop request")
        at_cut = {k: _loops(run, k) for k in (1, 2)}
        netns("partition")
        t_cut = time.monotonic()
        wait_for(
            lambda: all(_rec(run, a, b)["leaves"] >= 1 for a, b in ((1, 2), (2, 1))),
            part_s + 3 * lease,
            "both to see the other leave",
        )
        left_after = time.monotonic() - t_cut
        wait_for(lambda: time.monotonic() - t_cut >= part_s, part_s + 1, "the partition's end")
        netns("heal")
        t_heal = time.monotonic()
        wait_for(
            lambda: all(_rec(run, a, b)["joins"] >= 2 for a, b in ((1, 2), (2, 1))),
            60,
            "both to see the other again",
        )
        rejoined_after = time.monotonic() - t_heal
        weights_at_heal = {a: _rec(run, a, b)["weights_updates"] for a, b in ((1, 2), (2, 1))}

        def holds_final(a: int, b: int) -> bool:
            """a holds b's final field: b's SLAM is over and a has b's last map version
            (sent after the heal, or before the cut when the exchange was that quick)."""
            st = read_json(run / f"agent{b}" / "status.json") or {}
            over = st.get("state") in ("lingering", "stopping", "done")
            return over and _rec(run, a, b)["weights_version"] >= st.get("map_version", 1) > 0

        def holds_poses(a: int, b: int) -> bool:
            """a holds b's latest keyframe poses (b's PoseUpdates versions count its sends),
            now or when b left: once both hold the other's final state the endgame ends the
            linger, and b may be gone, a's live version of it reset, before this looks."""
            st = read_json(run / f"agent{b}" / "status.json") or {}
            rec = _rec(run, a, b)
            held = max(rec["pose_version"], rec.get("pose_version_at_leave", 0))
            return held >= st.get("pose_update_batches", 1)

        wait_for(
            lambda: (
                _alive(procs, run)
                and pair_registered(run)
                and all(holds_final(a, b) for a, b in ((1, 2), (2, 1)))
            ),  # fmt: skip
            180,
            "both registered, each holding the other's final field",
        )
        # the pair settles after the heal: the final poses reach the rejoined peer
        wait_for(
            lambda: all(holds_poses(a, b) for a, b in ((1, 2), (2, 1))),
            60,
            "the peers' latest poses after the heal",
        )
        registered_after = time.monotonic() - t_heal
        _stop(procs, run)
    finally:
        _kill(procs)
    end = {k: _loops(run, k) for k in (1, 2)}
    print(
        f"partition {part_s:g} s (lease {lease:g} s): peers left {left_after:.1f} s after the"
        f" cut; after the heal rejoined in {rejoined_after:.1f} s, registered with the final"
        f" weights in {registered_after:.1f} s (weight updates at the heal {weights_at_heal});"
        f" loop counts at the cut {at_cut}, at the end"
        f" {end}"
    )
    for a, b in ((1, 2), (2, 1)):
        fr = read_json(run / f"agent{a}" / "frames.json")
        assert fr["registered"] and fr["component"] == [1, 2] and fr["root"] == 1
        rec = _rec(run, a, b)
        # one partition, one return (and a second leave if the other stopped first)
        assert rec["joins"] == 2 and rec["leaves"] in (1, 2), rec
        assert rec["bad_msgs"] == 0
        assert read_json(run / f"agent{a}" / "status.json")["state"] == "done"


class _KernelCounter:
    """Samples the tbf qdiscs' 'Sent N bytes' of both ends (the kernel's count of what
    each namespace sent) every `every_s` from a thread: samples[side] = [(t, bytes)]."""

    def __init__(self, netns, every_s: float = 0.5):
        import threading

        self.netns, self.every_s = netns, every_s
        self.samples = {"a": [], "b": []}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            out = self.netns("stats", check=False).stdout
            t = time.monotonic()
            for side in ("a", "b"):
                try:
                    self.samples[side].append((t, tbf_sent_bytes(out, side)))
                except (IndexError, AttributeError):
                    pass
            self._stop.wait(self.every_s)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=10)

    def max_window(self, side: str, window_s: float) -> int:
        """Most bytes between two samples at most window_s apart."""
        s, best, i = self.samples[side], 0, 0
        for j in range(len(s)):
            while s[j][0] - s[i][0] > window_s:
                i += 1
            best = max(best, s[j][1] - s[i][1])
        return best


def test_50kBps_link_budget_in_every_5s_window(synth_scene, netns, tmp_path):
    link_Bps, budget, burst = 50_000, 25_000, 20_000
    data = synth_scene(overlap=OVERLAP)
    run = tmp_path / "run"
    run.mkdir()
    netns("shape", f"{link_Bps * 8 // 1000}kbit", "32kbit", "400ms")
    extra = ["--linger", "90", "--set", "agent.wait_peers=1", "--set", "agent.fps=6"]
    extra += ["--budget", f"{budget}B/s", "--burst", f"{burst}B"]
    counter = _KernelCounter(netns)
    procs = _start_pair(netns, data, run, extra)
    try:
        # and the kernel sampled for >= 10 s (a fast exchange registers sooner than that)
        wait_for(
            lambda: _alive(procs, run) and pair_registered(run)
            and min(len(v) for v in counter.samples.values()) >= 20,
            240,
            "both registered, with weights from each other, 10 s of kernel samples",
        )  # fmt: skip
        _stop(procs, run)
    finally:
        _kill(procs)
        counter.stop()
    import numpy as np

    bound = budget * 5.0 + burst
    for a, b in ((1, 2), (2, 1)):
        side = SIDES[a]
        kernel = counter.max_window(side, 5.0)
        l = read_json(run / f"agent{a}" / "links.json")["links"][str(b)]
        counted = l["max_5s_bytes"]  # exact (the series is binned past its last 10 s)
        delay, deferred = l["channel_max_delay_s"], l["channel_deferred_bytes"]
        rec = _rec(run, b, a)  # what b got from a
        sent = read_json(run / f"agent{a}" / "status.json")
        held = np.load(run / f"agent{b}" / "peers" / f"agent{a}_weights.npz")
        fp32 = sum(4 * held[k].size for k in held.files if k.startswith("t_"))
        full = [r[2] for r in rec["weights_replies"] if r[1] == "weights_full"]
        print(
            f"{a} -> {b}: max bytes in a 5 s window: kernel {kernel} B (tbf, sampled every"
            f" {counter.every_s} s), counted {counted:.0f} B, budget bound {bound:.0f} B;"
            f" deferred by channel {deferred} B, max delay by channel {delay} s; full weights"
            f" {full} B of {fp32} B in float32; keyframes {sent['keyframes']} sent,"
            f" {rec['keyframes']} held, pose version {rec['pose_version']}; abandoned by the"
            f" stop {l['stop_abandoned_bytes']} B, {l['stop_incomplete_msgs']} messages; {b}"
            f" saw {a} join {rec['joins']}x, leave {rec['leaves']}x"
        )
        assert len(counter.samples[side]) >= 20
        # the kernel's count (TCP/IP headers, acks and zenoh's own keep-alives included)
        assert counted <= bound * 1.02 and kernel <= bound * 1.1
        assert kernel >= 0.2 * budget * 5  # it did carry the exchange
        # descriptors and poses all arrived and never waited long; weights waited
        assert rec["keyframes"] == sent["keyframes"] and rec["msgs"]["pose_upd"] >= 1
        assert deferred.get("weights", 0) > 0 and l["expired_bytes"] == 0
        assert max(delay.get("desc", 0), delay.get("pose", 0)) < delay["weights"]
        # and went coarser: the full snapshot in float16, not the float32 of the field
        assert full and max(full) < 0.6 * fp32
        # nothing was given up while both ran (what was still queued or half received when
        # both were stopped at once, by SIGTERM, is counted apart: stop_abandoned_bytes)
        assert l["abandoned_bytes"] == 0 and l["incomplete_msgs"] == 0


def _quiescent(run):
    """Both agents with no registration open (every exchange started has ended)."""
    lp = [_loops(run, k) for k in (1, 2)]
    return all(lp) and all(l["open"] == 0 for l in lp)


def test_10pct_packet_loss_every_exchange_completes(synth_scene, netns, tmp_path):
    _need_nft()
    data = synth_scene(overlap=OVERLAP)
    run = tmp_path / "run"
    run.mkdir()
    netns("loss", "10")  # nftables numgen random mod 100 < 10: drop, both ways
    extra = ["--linger", "90", "--set", "agent.wait_peers=1", "--set", "agent.fps=6"]
    procs = _start_pair(netns, data, run, extra)
    try:
        wait_for(
            lambda: _alive(procs, run) and pair_registered(run) and _quiescent(run),
            240,
            "both registered, weights from each other, no registration open",
        )
        for k in (1, 2):  # every keyframe descriptor crossed
            n = read_json(run / f"agent{k}" / "status.json")["keyframes"]
            wait_for(lambda k=k, n=n: _rec(run, 3 - k, k)["keyframes"] >= n, 60, "descriptors")
        _stop(procs, run)
        drops = dict(line.split() for line in netns("drops").stdout.split("\n") if line)
        retrans = {
            side: netns("exec", side, "nstat", "-saz", "TcpRetransSegs").stdout.split()[-2]
            for side in ("a", "b")
        }
    finally:
        _kill(procs)
    lp = {k: read_json(run / f"agent{k}" / "frames.json")["counts"] for k in (1, 2)}
    print(f"nftables dropped {drops} packets, TCP retransmitted {retrans}; loop counts {lp}")
    assert int(drops["a"]) > 0 and int(drops["b"]) > 0  # the loss was real,
    # (TCP retransmissions are printed, not asserted: in a short quiet run the drops can all
    # hit pure ACKs and keep-alives, which later ones replace: 0 / 0 after 22 / 4 drops once)
    for a, b in ((1, 2), (2, 1)):
        c, o = lp[a], lp[b]
        # nothing given up; every result a check produced was applied by its peer once
        assert c["timeouts"] == 0 and c["abandoned"] == 0, c
        assert c["open"] == 0 and c["unacked"] == 0
        assert o["results_applied"] == c["accepted"] and c["checks"] >= c["accepted"]
        assert c["unsolicited"] == 0 and c["results_forged"] == 0
        rec = _rec(run, a, b)
        assert rec["bad_msgs"] == 0 and rec["weights_failures"] == 0 and rec["joins"] == 1
        l = read_json(run / f"agent{a}" / "links.json")["links"][str(b)]
        assert l["incomplete_msgs"] == 0 and l["abandoned_bytes"] == 0
        assert l["expired_bytes"] == 0 and l["send_errors"] == 0
    assert lp[1]["checks"] + lp[2]["checks"] >= 1


def _silence(netns, side: str, pid: int) -> int:
    """Drop whatever `side`'s kernel would still send on pid's TCP connections (the FIN
    or RST of a killed process): the peer keeps them open until its lease runs out, as
    for a host that lost power. Returns the connections silenced."""
    n = 0
    netns("exec", side, "nft", "add", "table", "inet", "mcnd_silent")
    netns("exec", side, "nft", "add", "chain", "inet", "mcnd_silent", "out",
          "{ type filter hook output priority 0; }")  # fmt: skip
    for line in netns("exec", side, "ss", "-tnpH").stdout.splitlines():
        f = line.split()
        if len(f) < 6 or f"pid={pid}," not in line:
            continue
        (_, sport), (dst, dport) = f[3].rsplit(":", 1), f[4].rsplit(":", 1)
        netns("exec", side, "nft", "add", "rule", "inet", "mcnd_silent", "out",
              "ip", "daddr", dst, "tcp", "sport", sport, "tcp", "dport", dport, "drop")  # fmt: skip
        n += 1
    return n


def test_peer_restarts_with_a_new_zenoh_session(synth_scene, netns, tmp_path):
    """Agent 2 is killed with SIGKILL and started again, same command plus --resume (a new
    process, zenoh session and zenoh id), twice:

    1. on a healthy link: zenoh shows agent 1 the leave and the new join at once;
    2. silently: its connections dropped by nftables before the kill, so no FIN or RST
       reaches agent 1, whose lease on the old session has not run out when the new
       one comes: zenoh shows no leave and no join (the new session's token arrives
       while the old one's is still held), only the hello from a new process tells.

    Either way agent 1 keeps one record of agent 2, takes the new process's messages
    (sequence numbers afresh: none counted as a replay), sends it its keyframes again,
    and both end registered; agent 2's trajectory has every frame."""
    _need_nft()
    from mcnd.data import open_sequence
    from tests.integration.test_resume import _saved_frame

    data = synth_scene(overlap=OVERLAP)
    run = tmp_path / "run"
    run.mkdir()
    n_frames = len(open_sequence(data / "agent2"))
    lease = 60.0  # > a daemon's start on a loaded machine: the silent session outlives it
    extra = ["--linger", "90", "--set", "agent.wait_peers=1", "--set", "agent.resume_every_s=0.01"]
    extra += ["--set", f"net.lease_s={lease:g}"]
    procs = {1: _start(netns, 1, data, run, extra + ["--set", "agent.fps=6"])}
    b_extra = extra + ["--set", "agent.fps=3"]  # agent 2 is still mapping when killed
    procs[2] = _start(netns, 2, data, run, b_extra)
    state_pt = run / "agent2" / "resume" / "state.pt"
    st2 = lambda: read_json(run / "agent2" / "status.json")  # noqa: E731
    hello_pid = lambda: (_rec(run, 1, 2)["hello"] or {}).get("pid")  # noqa: E731
    seen = []  # (how, killed at frame, status before, status after)

    def restart(how: str, log_name: str) -> None:
        before = st2()
        if how == "silent":
            assert _silence(netns, "b", procs[2].pid) >= 1
            t_cut = time.monotonic()
        procs[2].kill()
        assert procs[2].wait(timeout=30) == -signal.SIGKILL
        killed_at = _saved_frame(state_pt)
        if how == "healthy":
            wait_for(lambda: _rec(run, 1, 2)["leaves"] >= 1, 30, "agent 1 to see agent 2 leave")
        procs[2] = _start(netns, 2, data, run, b_extra + ["--resume"], log_name=log_name)
        wait_for(
            lambda: _alive(procs, run) and (st := st2()) and st["zid"] != before["zid"],
            120,
            "the new agent 2's session",
        )  # fmt: skip
        wait_for(
            lambda: _alive(procs, run) and hello_pid() == st2()["pid"],
            60,
            "agent 1 to take the new agent 2's hello",
        )
        if how == "silent":  # taken while agent 1 still held the old session
            assert time.monotonic() - t_cut < lease
        text = (run / log_name).read_text()
        assert int(text.split("resumed at frame ")[1].split()[0]) >= killed_at
        seen.append((how, killed_at, before, st2()))

    try:
        wait_for(
            lambda: _alive(procs, run) and _rec(run, 1, 2) and _rec(run, 1, 2)["keyframes"] >= 2
            and _saved_frame(state_pt) >= 8,
            120,
            "agent 1 to hold agent 2's keyframes, agent 2 a resume state past frame 8",
        )  # fmt: skip
        restart("healthy", "agent2b.log")
        rec = _rec(run, 1, 2)
        assert rec["joins"] == 2 and rec["leaves"] == 1 and rec["restarts"] == 0, rec
        restart("silent", "agent2c.log")
        wait_for(
            lambda: _alive(procs, run) and pair_registered(run)
            and _rec(run, 2, 1)["keyframes"] >= 2 and st2()["state"] == "lingering",
            240,
            "both registered, the new agent 2 at its sequence's end with agent 1's keyframes",
        )  # fmt: skip
        _stop(procs, run)
    finally:
        _kill(procs)
    rec = _rec(run, 1, 2)
    for how, killed_at, before, after in seen:
        print(
            f"{how}: agent 2 killed at frame {killed_at}; zenoh id {before['zid'][:8]} ->"
            f" {after['zid'][:8]}, pid {before['pid']} -> {after['pid']}"
        )
    print(
        f"agent 1's record of agent 2: {rec['joins']} joins, {rec['leaves']} leaves,"
        f" {rec['restarts']} restart told by the hello alone, {rec['bad_msgs']} bad"
    )
    assert [p.name for p in (run / "agent1" / "peers").glob("agent*.json")] == ["agent2.json"]
    # 1: zenoh's leave and join; 2: the hello (a synthesised leave and join)
    assert rec["restarts"] == 1 and rec["joins"] == 3 and rec["leaves"] in (2, 3), rec
    assert rec["bad_msgs"] == 0, rec["bad_reasons"]  # no replays
    assert rec["hello"]["pid"] == seen[-1][3]["pid"]
    assert read_json(run / "agent1" / "status.json")["loops"]["verified_peers"] == [2]
    traj = (run / "agent2" / "traj.txt").read_text().splitlines()
    assert len([ln for ln in traj if ln and not ln.startswith("#")]) == n_frames
