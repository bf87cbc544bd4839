"""bench/soak.py's RSS summary: the slopes of the trimmed RSS, of the data in use and of the
RSS the data does not explain (issue #11 item 6)."""

from __future__ import annotations

import pytest

from bench.soak import growth_parts, rss_summary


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
    assert "anon_bins_slope" not in r  # no anonymous RSS reported
    # the anonymous RSS: the trimmed RSS less code pages first touched (+1 MB / 100 frames)
    anon = [(*x, x[6] - 140.0 - 1.0 * x[1] / 100) for x in s]
    r = rss_summary(anon, warmup=100, n_frames=600)
    assert r["anon_bins_slope"] == pytest.approx(2.0)
    assert r["anon_minus_data_bins_slope"] == pytest.approx(-1.0)
    # samples of a daemon that reports no data (the base): those columns are absent
    old = [x[:7] for x in s]
    r = rss_summary(old, warmup=100, n_frames=600)
    assert "trimmed_bins_slope" in r and "data_bins_slope" not in r and "data_kinds" not in r


def test_growth_parts_split_the_rss_after_warm_up():
    def sample(frame, kf, arena, file, final=False):
        heap = 100.0 + 0.01 * kf  # 10 kB a keyframe in use in glibc's heap
        return {"frame": frame, "final": final, "keyframes": kf, "rss_file_mb": file,
                "rss_anon_mb": heap - 5.0 + arena + 7.0, "malloc_used_mb": heap,
                "store_unwritten_mb": 5.0, "pymalloc_arena_mb": arena,
                "pymalloc_used_mb": arena - 1.0, "pymalloc_empty_pool_mb": 0.5,
                "rss_trimmed_mb": heap - 5.0 + arena + 7.0 + file}  # fmt: skip

    s = [sample(100, 40, 70.0, 140.0), sample(300, 140, 71.0, 143.0),  # warm-up: not counted
         sample(600, 240, 72.0, 143.0), sample(1100, 440, 72.0, 143.0),
         sample(1100, 440, 90.0, 150.0, final=True)]  # fmt: skip
    r = growth_parts(s, warmup=300)
    assert r["frames"] == (300, 1100) and r["keyframes"] == 300
    p = r["parts"]
    assert p["heap_in_use"][1] == pytest.approx(10.0)  # kB / keyframe
    assert p["arenas"][0] == pytest.approx(100 * 1.0 / 800)  # MB / 100 frames
    assert p["file"][0] == pytest.approx(0.0) and p["anon_rest"][0] == pytest.approx(0.0)
    assert p["trimmed"][0] == pytest.approx(p["anon"][0] + p["file"][0])
    assert growth_parts(s[:1], warmup=0) == {}
    # the last frame's sample (the end-of-run phase begins) is left out given n_frames
    end = growth_parts([*s[:4], sample(1200, 480, 99.0, 143.0)], warmup=300, n_frames=1200)
    assert end["frames"] == (300, 1100) and end["parts"] == p
