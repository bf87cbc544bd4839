"""bench/soak.py's RSS summary: the slopes of the trimmed RSS, of the data in use and of the
RSS the data does not explain (issue #11 item 6)."""

from __future__ import annotations

import pytest

from bench.soak import rss_summary


def test_rss_minus_data_is_flat_when_the_growth_is_the_data():
    s = []
    for f in range(0, 600, 5):  # (t, frame, state, rss, cpu, kf, trimmed, data, malloc, kinds)
        data = 10.0 + 3.0 * f / 100  # the map grows 3 MB / 100 frames
        kinds = {"keyframes": 2.0 * f / 100, "tracker": 10.0 + 1.0 * f / 100}
        s.append((f, f, "running", 400.0 + f % 20, f, f // 2, 300.0 + data, data, 150.0, kinds))
    s.append((700, 600, "running", 500.0, 700, 300, 999.0, 1.0, 1.0, {}))  # outputs: not the loop
    r = rss_summary(s, warmup=100, n_frames=600)
    assert r["trimmed_bins_slope"] == pytest.approx(3.0)
    assert r["data_bins_slope"] == pytest.approx(3.0)
    assert r["trimmed_minus_data_bins_slope"] == pytest.approx(0.0, abs=1e-9)
    assert r["trimmed_minus_malloc_bins_slope"] == pytest.approx(3.0)
    assert r["data_kinds"]["keyframes"][0] == pytest.approx(2.0)
    assert r["data_kinds"]["tracker"][0] == pytest.approx(1.0)
    # samples of a daemon that reports no data (the base): those columns are absent
    old = [x[:7] for x in s]
    r = rss_summary(old, warmup=100, n_frames=600)
    assert "trimmed_bins_slope" in r and "data_bins_slope" not in r and "data_kinds" not in r
