"""Plots of evaluation results (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def top_view_axes(points: np.ndarray) -> tuple[int, int]:
    """The two world axes of largest extent of (N, 3) points (the 'top view' plane), in order."""
    ext = np.ptp(points, axis=0)
    a, b = sorted(np.argsort(ext)[-2:])
    return int(a), int(b)


def plot_trajectories(
    path: str | Path,
    tracks: list[tuple[str, np.ndarray, np.ndarray]],
    title: str = "",
) -> Path:
    """Top view of GT vs aligned estimate for each (name, gt (N, 3), est (N, 3)); writes PNG.

    The plane is the two axes of largest GT extent; grey segments join
    matched poses (the ATE errors).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    allgt = np.concatenate([g for _, g, _ in tracks])
    a, b = top_view_axes(allgt)
    names = "xyz"
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    for k, (name, gt, est) in enumerate(tracks):
        c = f"C{k % 10}"
        step = max(1, len(gt) // 200)
        for p, q in zip(gt[::step], est[::step], strict=True):
            ax.plot([p[a], q[a]], [p[b], q[b]], color="0.75", lw=0.5, zorder=1)
        ax.plot(gt[:, a], gt[:, b], "--", color=c, lw=1.2, label=f"{name} GT", zorder=2)
        ax.plot(est[:, a], est[:, b], "-", color=c, lw=1.6, label=f"{name} estimate", zorder=3)
        ax.plot(gt[0, a], gt[0, b], "o", color=c, ms=5, zorder=4)
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
