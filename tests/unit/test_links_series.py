"""The links' cumulative series are bounded while their worst windows stay exact."""

from __future__ import annotations

import numpy as np

from mcnd.eval.linkreport import binned_rate, max_window_bytes
from mcnd.net.links import SERIES_HIST_POINTS, SERIES_MIN_DT_S, SERIES_RECENT_S, CumSeries


def _append_all(series: list[list[float]], t: float, total: int) -> None:
    """The old unbounded series: every point kept (merged closer than SERIES_MIN_DT_S)."""
    t = round(t, 4)
    if len(series) >= 2 and t - series[-2][0] < SERIES_MIN_DT_S:
        series[-1] = [t, total]
    else:
        series.append([t, total])


def test_series_is_bounded_and_its_worst_windows_exact():
    rng = np.random.default_rng(0)
    cs, ref = CumSeries((1.0, 5.0)), [[0.0, 0]]
    t, total, checked = 0.0, 0, 0
    for i in range(30_000):
        # mostly ~0.2 s apart, some bursts (merged points), some long pauses
        r = rng.random()
        t += 0.005 if r < 0.2 else (8.0 if r > 0.998 else rng.exponential(0.2))
        total += int(rng.integers(64, 30_000))
        cs.append(t, total)
        _append_all(ref, t, total)
        if i % 3000 == 2999:
            for w in (1.0, 5.0):
                assert cs.peak(w) == max_window_bytes(ref, w)
            pts = cs.points()
            assert pts[-1] == ref[-1]
            if cs.bin_s <= 5.0:  # rates binned by a multiple of bin_s are exact
                assert binned_rate(pts, 5.0, t) == binned_rate(ref, 5.0, t)
            checked += 1
    assert checked == 10
    pts = cs.points()
    # every point of the last SERIES_RECENT_S seconds is kept as it was
    recent = [p for p in ref if p[0] >= t - SERIES_RECENT_S]
    assert pts[-len(recent) :] == recent
    # bounded: the history's points plus the recent span, against ~25k points unbounded
    assert len(ref) > 20_000
    assert len(cs) == len(pts) <= SERIES_HIST_POINTS + len(recent) + 2
    assert cs.bin_s > 1.0  # the history was coarsened on the way
    # what is kept is a subsequence of the full series (no made-up points), ends included
    keep = {tuple(p) for p in ref}
    assert all(tuple(p) in keep for p in pts) and pts[0] == [0.0, 0]


def test_worst_window_before_any_point_and_right_after_the_first():
    cs = CumSeries((5.0,))
    assert cs.peak(5.0) == 0 and cs.points() == [[0.0, 0]]
    cs.append(2.0, 100)
    assert cs.peak(5.0) == 100
    cs.append(2.001, 150)
    cs.append(2.01, 170)  # within SERIES_MIN_DT_S of the point before the last: merged
    assert cs.points() == [[0.0, 0], [2.0, 100], [2.01, 170]] and cs.peak(5.0) == 170
    cs.append(7.005, 200)  # 5.005 s after the first send: that one is out of the window
    assert cs.peak(5.0) == 170 and cs.peak(5.0) == max_window_bytes(cs.points(), 5.0)
    # a send exactly 5 s after another: both in one window (as max_window_bytes counts it)
    cs = CumSeries((5.0,))
    for t, c in ((2.0, 100), (3.0, 120), (7.0, 200)):
        cs.append(t, c)
    assert cs.peak(5.0) == 200 == max_window_bytes(cs.points(), 5.0)


def test_plots_bin_at_the_series_coarsest_bins():
    """A long link's links.json says the coarsest bin of its series; the report plots at it,
    so the plotted rates equal those of the full series (1 s bins would pile a decimated
    bin's bytes into one second)."""
    from mcnd.eval.linkreport import LinkRow

    rng = np.random.default_rng(1)
    cs, ref = CumSeries(), [[0.0, 0]]
    t, total = 0.0, 0
    while cs.bin_s == 1.0 or t < 3000.0:  # ~17 min of sends widen the bins to 5 s
        t += rng.exponential(0.2)
        total += int(rng.integers(64, 30_000))
        cs.append(t, total)
        _append_all(ref, t, total)
    assert cs.bin_s == 5.0
    row = LinkRow(1, 2, None, 0.0, t, total, 0, 0, 0, 0, 0.0, 0.0, 0.0, None, [])
    row.series_bin_s = cs.bin_s
    b = row.plot_bin_s(1.0)
    assert b == 5.0 and row.plot_bin_s(10.0) == 10.0
    assert binned_rate(cs.points(), b, t) == binned_rate(ref, b, t)
    assert binned_rate(cs.points(), 1.0, t) != binned_rate(ref, 1.0, t)  # why: 1 s is wrong


def test_totals_say_the_coarsest_bin_of_the_links_series():
    import math

    from mcnd.net.links import Links
    from mcnd.net.memory import MemoryBus, MemoryTransport

    link = Links(MemoryTransport(MemoryBus(), "a"), 1, math.inf, 10_000).get(2)
    assert link.totals().series_bin_s == 1.0
    link.recv_series.bin_s = 5.0  # the received side decimated further (more points)
    assert link.totals().series_bin_s == 5.0
    assert link.totals().to_json()["series_bin_s"] == 5.0
