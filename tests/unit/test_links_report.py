"""The link report: window maxima, binned rates, tables and plots from links.json; CLI errors."""

from __future__ import annotations

import json
import math

import pytest

from cli.main import main
from mcnd.eval.linkreport import (
    binned_rate,
    build_report,
    format_tables,
    format_totals,
    max_window_bytes,
    write_plots,
)
from mcnd.net.links import Links
from mcnd.net.memory import MemoryBus, MemoryTransport


def test_max_window_bytes():
    # sends of 100 B at t = 0, 1, 2, ... 9 (cumulative series with a zero start)
    series = [[0.0, 0]] + [[float(t), 100 * (t + 1)] for t in range(10)]
    assert max_window_bytes(series, 0.5) == 100
    assert max_window_bytes(series, 1.0) == 200
    assert max_window_bytes(series, 4.0) == 500
    assert max_window_bytes(series, 100.0) == 1000
    assert max_window_bytes([[0.0, 0]], 5.0) == 0


def test_binned_rate():
    series = [[0.0, 0], [0.5, 1000], [1.5, 3000]]
    x, y = binned_rate(series, 1.0, 2.0)
    assert x == [0.5, 1.5] and y == [1000.0, 2000.0]


def _run_folder(tmp_path, budget=10_000.0):
    """A run with agents 1 and 2 whose links.json come from real Links on the memory bus."""
    bus = MemoryBus()
    ta, tb = MemoryTransport(bus, "a"), MemoryTransport(bus, "b")
    la = Links(ta, 1, budget, 4_000, chunk_bytes=2_000)
    lb = Links(tb, 2, math.inf, 1e6)
    tb.subscribe("k/1/to/2/*", lambda m: lb.get(1).receive(m.key.rsplit("/", 1)[1], m))
    la.get(2).send("desc", "k/1/to/2/desc", b"d" * 500)
    la.get(2).send("weights", "k/1/to/2/weights", b"w" * 6_000)
    assert la.get(2).flush(10)
    for agent, links in ((1, la), (2, lb)):
        d = tmp_path / f"agent{agent}"
        d.mkdir()
        (d / "links.json").write_text(json.dumps(links.report()))
    la.close()
    lb.close()
    return tmp_path


def test_report_from_links_json(tmp_path):
    run = _run_folder(tmp_path)
    rep = build_report(run)
    assert rep.agents == [1, 2]
    (l12,) = [l for l in rep.links if (l.src, l.dst) == (1, 2)]
    ch = {c.channel: c for c in l12.channels}
    assert ch["desc"].sent_msgs == 1 and ch["weights"].sent_msgs == 1
    assert l12.sent_bytes == ch["desc"].sent_bytes + ch["weights"].sent_bytes
    assert l12.within_budget is True
    assert l12.deferred_bytes > 0  # 6.5 kB against a 4 kB burst had to wait
    (l21,) = [l for l in rep.links if (l.src, l.dst) == (2, 1)]
    assert l21.recv_bytes == l12.sent_bytes and l21.budget_Bps is None
    text = format_tables(rep)
    assert "link 1 -> 2" in text and "weights" in text and "yes" in text
    assert "1 -> 2" in format_totals(rep)
    paths = write_plots(rep, run / "plots")
    assert [p.name for p in paths] == ["link_1_to_2.png", "link_2_to_1.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_report_flags_a_link_over_budget(tmp_path):
    d = tmp_path / "agent1"
    d.mkdir()
    series = [[0.0, 0]] + [[0.1 * i, 20_000 * i] for i in range(1, 51)]  # 1 MB in 5 s
    doc = {
        "agent": 1,
        "t_s": 5.0,
        "links": {
            "2": {
                "budget_Bps": 100_000,
                "burst_bytes": 64_000,
                "sent_bytes": 1_000_000,
                "series": series,
            }
        },
    }
    (d / "links.json").write_text(json.dumps(doc))
    (l,) = build_report(tmp_path).links
    assert l.within_budget is False and "NO" in format_tables(build_report(tmp_path))


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["start", "--agent", "1", "--data", "nowhere", "--budget", "fast"], "--budget"),
        (["start", "--agent", "1", "--data", "nowhere", "--burst", "-3kB"], "--burst"),
        (["start", "--agent", "1", "--data", "nowhere"], "nowhere"),
        (["launch", "--agents", "2", "--data", "nowhere"], "nowhere"),
        (["launch", "--agents", "2", "--data", ".", "--budget", "1 parsec"], "--budget"),
        (["report", "."], "links.json"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_start_rejects_a_negative_replay_rate(tiny_scene, tmp_path, capsys):
    argv = ["start", "--agent", "1", "--data", str(tiny_scene / "agent1")]
    assert main(argv + ["--out", str(tmp_path / "r"), "--set", "agent.fps=-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "agent.fps" in err and len(err.splitlines()) == 1
