"""Per-link reports of a run: tables of bytes by channel, rates against the budget, plots."""

from __future__ import annotations


def max_window_bytes(series: list[list[float]], window_s: float) -> float:
    """Most bytes sent within any window of `window_s` seconds.

    series: cumulative [[t_s, bytes], ...] with one point per send (as
    links.json holds it); the bytes of point i are c_i - c_{i-1}.
    """
    best, i = 0.0, 1
    for j in range(1, len(series)):
        while series[j][0] - series[i][0] > window_s:
            i += 1
        best = max(best, series[j][1] - series[i - 1][1])
    return best
