"""`mcnd report RUN --html`: one self-contained page for a run (images embedded).

What a page shows, from the files of the run folder (each section only when
its files are there):
- per-agent scores: frames, keyframes, submaps, map size, mapping time, PSNR
  on training views, tracking states, and, with ground truth, the ATE;
- trajectories from above: each agent in its own frame (aligned to its GT
  when given), and the agents in the global frame (global_traj.txt) under
  ONE alignment, as the global ATE is scored;
- per-link bandwidth over time, by channel when links.json has the
  per-channel series, with the budget as a line; MB by channel;
- inter-agent loops (frames.json edges) on a timeline.

Ground truth comes from `--gt SCENE`: SCENE/agent<k>/ holds agent k's
sequence (traj.txt or groundtruth.txt), as `mcnd synth` and `mcnd split`
write them. Nothing here reads a ground-truth pose into a daemon: the page
is made after the run.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcnd.errors import InputError
from mcnd.eval.linkreport import CHANNEL_ORDER, LinkReport, agent_dirs, binned_rate, build_report
from mcnd.eval.trajectory import AteResult, Trajectory, global_ate, read_trajectory

GT_NAMES = ("traj.txt", "groundtruth.txt")


@dataclass
class AgentRun:
    """One agent's folder, read: what the page needs of it."""

    agent: int
    path: Path
    report: dict = field(default_factory=dict)  # report.json ({} when missing)
    status: dict = field(default_factory=dict)  # status.json
    frames: dict = field(default_factory=dict)  # frames.json (registration state)
    traj: Trajectory | None = None  # own frame
    global_traj: Trajectory | None = None
    gt: Trajectory | None = None
    ate: AteResult | None = None  # own frame, SE(3)-aligned to its GT


@dataclass
class RunPage:
    run: Path
    agents: list[AgentRun]
    links: LinkReport | None
    global_ate: AteResult | None
    global_per_agent: list[AteResult]


def _read_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    return doc if isinstance(doc, dict) else {}


def _agent_id(d: Path, fallback: int) -> int:
    tail = d.name[5:] if d.name.startswith("agent") else ""
    return int(tail) if tail.isdigit() else fallback


def _gt_for(gt_dir: Path, agent: int) -> Trajectory | None:
    for base in (gt_dir / f"agent{agent}", gt_dir):
        for name in GT_NAMES:
            if (base / name).is_file():
                return read_trajectory(base / name)
    return None


def collect(run: str | Path, gt_dir: str | Path | None = None) -> RunPage:
    """Read a run folder (RUN/agent<k>/ or a single agent's folder) into a RunPage."""
    run = Path(run)
    if not run.is_dir():
        raise InputError(run, "no such run folder")
    try:
        dirs = agent_dirs(run)
        links = build_report(run)
    except InputError:
        dirs = [run] if (run / "traj.txt").is_file() else sorted(run.glob("agent*/"))
        links = None
    if not dirs:
        raise InputError(run, "no agent folders (agent<k>/) and no traj.txt here")
    gt_dir = Path(gt_dir) if gt_dir is not None else None
    if gt_dir is not None and not gt_dir.is_dir():
        raise InputError(gt_dir, "no such ground-truth folder")
    agents = []
    for n, d in enumerate(dirs, 1):
        a = AgentRun(_agent_id(d, n), d)
        a.report = _read_json(d / "report.json")
        a.status = _read_json(d / "status.json")
        a.frames = _read_json(d / "frames.json")
        if (d / "traj.txt").is_file():
            a.traj = read_trajectory(d / "traj.txt")
        if (d / "global_traj.txt").is_file():
            a.global_traj = read_trajectory(d / "global_traj.txt")
        if gt_dir is not None:
            a.gt = _gt_for(gt_dir, a.agent)
            if a.gt is not None and a.traj is not None and len(a.traj.poses) >= 3:
                a.ate = global_ate([a.traj], [a.gt], "se3")[0]
        agents.append(a)
    with_global = [a for a in agents if a.global_traj is not None and a.gt is not None]
    g_total, g_per = None, []
    if len(with_global) >= 1 and len(with_global) == len(agents):
        g_total, g_per = global_ate([a.global_traj for a in agents], [a.gt for a in agents], "se3")
    return RunPage(run, agents, links, g_total, g_per)


# --------------------------------------------------------------------------- figures


def _png(fig) -> str:
    """A matplotlib figure as a data: URI (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _top_axes(points: np.ndarray) -> tuple[int, int]:
    from mcnd.eval.plots import top_view_axes

    return top_view_axes(points) if len(points) > 1 else (0, 1)


def _style_top_view(ax, ab: tuple[int, int], title: str) -> None:
    """Title, metre axes named by the plane's world axes, equal aspect, grid, legend."""
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("xyz"[ab[0]] + " (m)")
    ax.set_ylabel("xyz"[ab[1]] + " (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7)


def figure_own_trajectories(page: RunPage) -> str | None:
    """Each agent's trajectory in its own frame (on its GT by its own SE(3) alignment)."""
    agents = [a for a in page.agents if a.traj is not None and len(a.traj.poses)]
    if not agents:
        return None
    plt = _plt()
    n = len(agents)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), squeeze=False)
    for ax, a in zip(axes[0], agents, strict=True):
        if a.ate is not None:
            gt, est = a.ate.gt_positions, a.ate.est_positions
            ab = _top_axes(gt)
            ax.plot(gt[:, ab[0]], gt[:, ab[1]], "--", color="0.4", lw=1.2, label="GT")
            title = f"agent {a.agent}: ATE {a.ate.rmse_cm:.2f} cm (own SE(3) alignment)"
        else:
            est = a.traj.poses[:, :3, 3]
            ab = _top_axes(est)
            title = f"agent {a.agent} (own frame, no GT)"
        ax.plot(est[:, ab[0]], est[:, ab[1]], "-", color="C0", lw=1.5, label="estimate")
        ax.plot(est[0, ab[0]], est[0, ab[1]], "o", color="C0", ms=5)
        _style_top_view(ax, ab, title)
    fig.tight_layout()
    return _png(fig)


def figure_global_trajectories(page: RunPage) -> str | None:
    """All agents in the global frame, under one alignment when GT is given."""
    agents = [a for a in page.agents if a.global_traj is not None and len(a.global_traj.poses)]
    if not agents:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    if page.global_ate is not None:
        tracks = [
            (a.agent, r.gt_positions, r.est_positions)
            for a, r in zip(page.agents, page.global_per_agent, strict=True)
        ]
        title = f"global frame: global ATE {page.global_ate.rmse_cm:.2f} cm (one SE(3) alignment)"
    else:
        tracks = [(a.agent, None, a.global_traj.poses[:, :3, 3]) for a in agents]
        title = "global frame (no GT)"
    allp = np.concatenate([e for _, _, e in tracks])
    ab = _top_axes(allp)
    for k, (agent, gt, est) in enumerate(tracks):
        c = f"C{k % 10}"
        if gt is not None:
            ax.plot(
                gt[:, ab[0]],
                gt[:, ab[1]],
                "--",
                color=c,
                lw=1.0,
                alpha=0.7,
                label=f"agent {agent} GT",
            )
        ax.plot(est[:, ab[0]], est[:, ab[1]], "-", color=c, lw=1.6, label=f"agent {agent}")
    _style_top_view(ax, ab, title)
    fig.tight_layout()
    return _png(fig)


def figure_links(page: RunPage, bin_s: float = 1.0) -> list[tuple[str, str]]:
    """(caption, image) per directed link: kB/s over time, by channel when recorded."""
    if page.links is None:
        return []
    plt = _plt()
    out = []
    for l in page.links.links:
        fig, ax = plt.subplots(figsize=(7.5, 3.0))
        t_end, b = l.duration_s, l.plot_bin_s(bin_s)
        per_channel = l.channel_series or {}
        drawn = False
        for c in list(CHANNEL_ORDER) + sorted(set(per_channel) - set(CHANNEL_ORDER)):
            series = per_channel.get(c)
            if series and len(series) > 1 and series[-1][1] > 0:
                x, y = binned_rate(series, b, t_end)
                ax.step(x, [v / 1e3 for v in y], where="mid", label=c, lw=1.2)
                drawn = True
        if not drawn:
            x, y = binned_rate(l.series, b, t_end)
            if x:
                ax.step(x, [v / 1e3 for v in y], where="mid", label="all channels", lw=1.2)
        if l.budget_Bps is not None:
            ax.axhline(l.budget_Bps / 1e3, color="k", ls="--", lw=1, label="budget")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"sent kB/s ({b:g} s bins)")
        ax.set_title(f"link {l.src} -> {l.dst}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        out.append((f"link {l.src} &rarr; {l.dst}", _png(fig)))
    return out


def _edges(a: AgentRun) -> list[dict]:
    edges = a.frames.get("edges", [])
    return [e for e in edges if isinstance(e, dict)] if isinstance(edges, list) else []


def _edge_pair(e: dict) -> tuple[int, int] | None:
    for ka, kb in (("agent_a", "agent_b"), ("a", "b"), ("src", "dst")):
        if ka in e and kb in e:
            try:
                return int(e[ka]), int(e[kb])
            except (TypeError, ValueError):
                return None
    return None


def _edge_time(e: dict) -> float | None:
    for k in ("t_s", "time_s", "accepted_s"):
        v = e.get(k)
        if isinstance(v, int | float) and math.isfinite(v):
            return float(v)
    return None


def figure_loops(page: RunPage) -> str | None:
    """Accepted inter-agent loops on a timeline, one row per agent pair."""
    pts: list[tuple[float, str]] = []
    seen = set()
    for a in page.agents:
        for e in _edges(a):
            pair, t = _edge_pair(e), _edge_time(e)
            if pair is None or t is None:
                continue
            key = (min(pair), max(pair), round(t, 2))
            if key in seen:
                continue
            seen.add(key)
            pts.append((t, f"{min(pair)} - {max(pair)}"))
    if not pts:
        return None
    plt = _plt()
    rows = sorted({p for _, p in pts})
    fig, ax = plt.subplots(figsize=(7.5, 0.6 + 0.45 * len(rows)))
    for t, p in pts:
        ax.plot(t, rows.index(p), "D", color="C3", ms=6)
    ax.set_yticks(range(len(rows)), [f"agents {r}" for r in rows])
    ax.set_ylim(-0.7, len(rows) - 0.3)
    t_end = max([l.duration_s for l in page.links.links] if page.links else [], default=0.0)
    ax.set_xlim(0.0, max(t_end, max(t for t, _ in pts)) * 1.05 + 1e-3)
    ax.set_xlabel("time since start (s)")
    ax.set_title("verified inter-agent loops", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


# --------------------------------------------------------------------------- page

_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px} h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:8px 0;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2} td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #eee;margin:6px 0}
.note{color:#666;font-size:12px}
"""


def _fmt(v, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.{nd}f}"
    return html.escape(str(v))


def _table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _tracking_states(rep: dict) -> str:
    """report.json "tracking": {"ok": n, "weak": n, "lost": n, ...} as "ok / weak / lost"."""
    st = rep.get("tracking")
    if isinstance(st, dict) and any(k in st for k in ("ok", "weak", "lost")):
        return " / ".join(str(int(st.get(k, 0))) for k in ("ok", "weak", "lost"))
    return "-"


def _component(a: AgentRun) -> str:
    comp = a.frames.get("component")
    if isinstance(comp, list) and comp:
        return html.escape(", ".join(str(c) for c in comp))
    return "own frame" if a.frames else "-"


def agents_table(page: RunPage) -> str:
    head = [
        "agent",
        "frames",
        "keyframes",
        "submaps",
        "map MB",
        "map s/KF",
        "s/frame",
        "PSNR dB",
        "tracking ok / weak / lost",
        "ATE RMSE cm",
        "ATE max cm",
        "global frame with",
    ]
    rows = []
    for a in page.agents:
        r = a.report
        rows.append(
            [
                f"agent {a.agent}",
                _fmt(r.get("frames")),
                _fmt(r.get("keyframes")),
                _fmt(r.get("submaps")),
                _fmt(r.get("map_size_mb")),
                _fmt(r.get("map_time_per_keyframe_s")),
                _fmt(r.get("time_per_frame_s"), 3),
                _fmt(r.get("psnr_db")),
                _tracking_states(r),
                _fmt(a.ate.rmse_cm if a.ate else None),
                _fmt(a.ate.max_cm if a.ate else None),
                _component(a),
            ]
        )
    if page.global_ate is not None:
        rows.append(
            ["<b>global</b> (one alignment)"]
            + ["-"] * 8
            + [_fmt(page.global_ate.rmse_cm), _fmt(page.global_ate.max_cm), "-"]
        )
    return _table(head, rows)


def links_table(page: RunPage) -> str:
    if page.links is None:
        return "<p class=note>no links.json in this run (a single-agent run)</p>"
    chans = list(CHANNEL_ORDER)
    head = (
        ["link", "budget kB/s"]
        + [f"{c} MB" for c in chans]
        + ["total MB", "avg kB/s", "peak 1 s kB/s", "deferred MB", "within budget"]
    )
    rows = []
    for l in page.links.links:
        by = {c.channel: c.sent_bytes for c in l.channels}
        rows.append(
            [
                f"{l.src} &rarr; {l.dst}",
                _fmt(None if l.budget_Bps is None else l.budget_Bps / 1e3, 1),
            ]
            + [_fmt(by.get(c, 0) / 1e6, 3) for c in chans]
            + [
                _fmt(l.sent_bytes / 1e6, 3),
                _fmt(l.avg_Bps / 1e3, 1),
                _fmt(l.peak_1s_Bps / 1e3, 1),
                _fmt(l.deferred_bytes / 1e6, 3),
                {None: "-", True: "yes", False: "<b>NO</b>"}[l.within_budget],
            ]
        )
    return _table(head, rows)


def loops_table(page: RunPage) -> str:
    rows = []
    for a in page.agents:
        for e in _edges(a):
            pair = _edge_pair(e)
            rows.append(
                [
                    f"agent {a.agent}",
                    "-" if pair is None else f"{pair[0]} - {pair[1]}",
                    _fmt(e.get("kf_a", e.get("i"))),
                    _fmt(e.get("kf_b", e.get("j"))),
                    _fmt(e.get("inliers")),
                    _fmt(e.get("residual_m", e.get("residual")), 4),
                    _fmt(_edge_time(e), 1),
                ]
            )
    if not rows:
        return "<p class=note>no verified inter-agent loop in this run</p>"
    return _table(
        ["held by", "agents", "keyframe a", "keyframe b", "inliers", "residual", "t (s)"], rows
    )


def render_page(page: RunPage) -> str:
    """The whole HTML document (no scripts, every image embedded)."""
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>",
        f"<title>mcnd run {html.escape(page.run.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>mcnd run <code>{html.escape(str(page.run))}</code></h1>",
        f"<p class=note>{len(page.agents)} agent(s); "
        + (
            "scored against ground truth"
            if any(a.gt is not None for a in page.agents)
            else "no ground truth given (--gt SCENE)"
        )
        + "</p>",
        "<h2>Scores</h2>",
        agents_table(page),
    ]
    own = figure_own_trajectories(page)
    if own:
        parts += [
            "<h2>Trajectories, each agent in its own frame</h2>",
            f'<img alt="own trajectories" src="{own}">',
        ]
    glob = figure_global_trajectories(page)
    if glob:
        parts += [
            "<h2>Trajectories in the global frame</h2>",
            f'<img alt="global trajectories" src="{glob}">',
        ]
    parts += ["<h2>Links: bytes by channel</h2>", links_table(page)]
    for cap, img in figure_links(page):
        parts += [f"<h3>{cap}</h3>", f'<img alt="bandwidth {cap}" src="{img}">']
    parts += ["<h2>Inter-agent loops</h2>"]
    loops = figure_loops(page)
    if loops:
        parts.append(f'<img alt="loops timeline" src="{loops}">')
    parts += [loops_table(page), "</body></html>"]
    return "\n".join(parts) + "\n"


def write_html(
    run: str | Path, gt_dir: str | Path | None = None, out: str | Path | None = None
) -> Path:
    """Collect, render and write RUN/report.html (or `out`) atomically; returns the path."""
    from mcnd.fileio import write_atomic

    page = collect(run, gt_dir)
    path = Path(out) if out is not None else Path(run) / "report.html"
    write_atomic(path, render_page(page).encode("utf-8"))
    return path
