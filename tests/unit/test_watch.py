"""`mcnd status --watch`'s table: progress from the stats, rates from successive counters."""

from __future__ import annotations

from mcnd.agent.launch import AgentLive
from mcnd.agent.watch import Watch, render
from protocol import decode, encode
from protocol.messages import ChannelCount, LinkStats, PeerLink


def _stats(t: float, sent: int, weights: int, frame: int) -> LinkStats:
    link = PeerLink(
        peer=2,
        budget_Bps=100_000.0,
        sent_bytes=sent,
        channels=[ChannelCount("desc", sent - weights), ChannelCount("weights", weights)],
    )
    msg = LinkStats(
        agent=1,
        t_s=t,
        links=[link],
        state="running",
        frame=frame,
        n_frames=100,
        keyframes=frame // 4,
        fps=2.5,
        tracking="weak",
        component=[1, 2],
    )
    return decode(encode(msg, 1, 0)).msg  # as it arrives


def test_rates_from_two_samples():
    w = Watch()
    (r,) = w.rows([AgentLive(1, _stats(10.0, 10_000, 0, 20))])
    assert r.links[0].Bps is None and r.frame == 20 and r.component == [1, 2]
    (r,) = w.rows([AgentLive(1, _stats(12.0, 70_000, 50_000, 25)), AgentLive(3, None)][:1])
    assert r.links[0].Bps == 30_000.0
    assert r.links[0].by_channel == {"desc": 5_000.0, "weights": 25_000.0}
    text = render(
        w.rows([AgentLive(1, _stats(14.0, 70_000, 50_000, 30)), AgentLive(3, None)]), "default"
    )
    assert "2 live agent(s)" in text
    row = next(l for l in text.splitlines() if l.split()[:2] == ["1", "running"])
    assert row.split() == ["1", "running", "30/100", "7", "2.5", "weak", "2", "1,2"]
    assert "-> 2: 0.0 kB/s of 100 kB/s (0 %)" in text
    assert "    3  alive     (no stats yet)" in text


def test_bad_watch_flags(capsys):
    from cli.main import main

    assert main(["status", "--watch", "--interval", "0", "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "--interval" in capsys.readouterr().err
