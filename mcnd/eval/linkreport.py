"""Per-link reports of a run: bytes by channel, rates against the budget, deferred, plots.

Reads the `links.json` each daemon writes (see mcnd/net/links.py) from a run
folder (`RUN/agent<k>/links.json`, or one agent folder) and gives typed
rows; `format_tables` renders them as text and `write_plots` draws
bandwidth over time per link (matplotlib, Agg) into `RUN/plots/`.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from mcnd.errors import InputError

CHANNEL_ORDER = ("control", "pose", "loop", "desc", "weights")
ADHERENCE_SLACK = 1.05  # allowed rate slack over the budget in a window (timer jitter)


def max_window_bytes(series: list[list[float]], window_s: float) -> float:
    """Most bytes sent within any window of `window_s` seconds.

    series: cumulative [[t_s, bytes], ...] with one point per send; the bytes of point i
    are c_i - c_{i-1}. links.json's series hold every send only for their last 10 s (older
    points are binned, see mcnd.net.links.CumSeries): read a link's worst windows from its
    exact `max_1s_bytes` / `max_5s_bytes` instead.
    """
    best, i = 0.0, 1
    for j in range(1, len(series)):
        while series[j][0] - series[i][0] > window_s:
            i += 1
        best = max(best, series[j][1] - series[i - 1][1])
    return best


def binned_rate(
    series: list[list[float]], bin_s: float, t_end: float
) -> tuple[list[float], list[float]]:
    """Bytes/s in consecutive bins of `bin_s` from a cumulative series -> (bin centres, rates)."""
    if not series or t_end <= 0:
        return [], []
    ts = [p[0] for p in series]
    n = max(1, math.ceil(t_end / bin_s))

    def cum(t: float) -> float:
        i = bisect.bisect_right(ts, t) - 1
        return series[i][1] if i >= 0 else 0.0

    centres, rates = [], []
    for b in range(n):
        a, z = b * bin_s, (b + 1) * bin_s
        centres.append((a + z) / 2)
        rates.append((cum(z) - cum(a)) / bin_s)
    return centres, rates


@dataclass
class ChannelRow:
    channel: str
    sent_bytes: int
    sent_msgs: int
    recv_bytes: int
    recv_msgs: int


@dataclass
class LinkRow:
    """One directed link src -> dst as the sender `src` counted it."""

    src: int
    dst: int
    budget_Bps: float | None
    burst_bytes: float
    duration_s: float
    sent_bytes: int
    recv_bytes: int
    deferred_bytes: int
    abandoned_bytes: int
    expired_bytes: int
    avg_Bps: float
    peak_1s_Bps: float
    peak_5s_bytes: float
    within_budget: bool | None  # None when unlimited
    channels: list[ChannelRow]
    series: list[list[float]] = field(repr=False, default_factory=list)
    recv_series: list[list[float]] = field(repr=False, default_factory=list)
    # channel -> cumulative sent series [[t_s, bytes], ...] (links.json "channel_series")
    channel_series: dict[str, list[list[float]]] = field(repr=False, default_factory=dict)
    # the series are exact at multiples of this (links.json "series_bin_s": old points
    # decimated to bins, mcnd.net.links.CumSeries)
    series_bin_s: float = 1.0

    def plot_bin_s(self, bin_s: float) -> float:
        """The bin width to plot this link's rates at: `bin_s`, or the series' own bins
        where they are coarser (narrower bins would put a coarse bin's bytes in one)."""
        return max(float(bin_s), self.series_bin_s)

    @property
    def bound_5s_bytes(self) -> float | None:
        if self.budget_Bps is None:
            return None
        return ADHERENCE_SLACK * self.budget_Bps * 5.0 + self.burst_bytes


@dataclass
class LinkReport:
    run: Path
    agents: list[int]
    links: list[LinkRow]

    def to_json(self) -> dict:
        out = []
        for l in self.links:
            d = {
                k: v
                for k, v in vars(l).items()
                if k not in ("series", "recv_series", "channel_series", "channels")
            }
            d["channels"] = [vars(c) for c in l.channels]
            d["bound_5s_bytes"] = l.bound_5s_bytes
            out.append(d)
        return {"run": str(self.run), "agents": self.agents, "links": out}


def agent_dirs(run: str | Path) -> list[Path]:
    """The agent folders of a run (RUN/agent<k>/ with links.json), or RUN itself."""
    run = Path(run)
    if not run.is_dir():
        raise InputError(run, "no such run folder")
    if (run / "links.json").is_file():
        return [run]
    dirs = sorted(
        (d for d in run.glob("agent*") if (d / "links.json").is_file()),
        key=lambda d: int(d.name[5:]) if d.name[5:].isdigit() else 1 << 30,
    )
    if not dirs:
        raise InputError(run, "no links.json here nor in agent*/ (is this an mcnd run folder?)")
    return dirs


def load_links(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(path, f"cannot read links report: {e}") from None
    if not isinstance(doc, dict) or "links" not in doc or "agent" not in doc:
        raise InputError(path, "not a links report (needs 'agent' and 'links')")
    return doc


def build_report(run: str | Path) -> LinkReport:
    rows: list[LinkRow] = []
    agents = []
    for d in agent_dirs(run):
        doc = load_links(d / "links.json")
        src = int(doc["agent"])
        agents.append(src)
        t_end = float(doc.get("t_s", 0.0))
        for dst, l in sorted(doc["links"].items(), key=lambda kv: int(kv[0])):
            series = l.get("series", [])
            t_end_l = max(t_end, series[-1][0] if series else 0.0)
            budget = l.get("budget_Bps")
            # the link's exact worst windows (its series is decimated past its last 10 s);
            # an older links.json without them: off the series, which then held every send
            peak5 = l.get("max_5s_bytes")
            peak5 = max_window_bytes(series, 5.0) if peak5 is None else float(peak5)
            peak1 = l.get("max_1s_bytes")
            peak1 = max_window_bytes(series, 1.0) if peak1 is None else float(peak1)
            within = None
            if budget is not None:
                within = peak5 <= ADHERENCE_SLACK * budget * 5.0 + l.get("burst_bytes", 0.0)
            chans = l.get("channels", {})
            rows.append(
                LinkRow(
                    src=src,
                    dst=int(dst),
                    budget_Bps=budget,
                    burst_bytes=float(l.get("burst_bytes", 0.0)),
                    duration_s=t_end_l,
                    sent_bytes=int(l.get("sent_bytes", 0)),
                    recv_bytes=int(l.get("recv_bytes", 0)),
                    deferred_bytes=int(l.get("deferred_bytes", 0)),
                    abandoned_bytes=int(l.get("abandoned_bytes", 0)),
                    expired_bytes=int(l.get("expired_bytes", 0)),
                    avg_Bps=l.get("sent_bytes", 0) / t_end_l if t_end_l > 0 else 0.0,
                    peak_1s_Bps=peak1,
                    peak_5s_bytes=peak5,
                    within_budget=within,
                    channels=[
                        ChannelRow(
                            c,
                            int(chans.get(c, {}).get("sent_bytes", 0)),
                            int(chans.get(c, {}).get("sent_msgs", 0)),
                            int(chans.get(c, {}).get("recv_bytes", 0)),
                            int(chans.get(c, {}).get("recv_msgs", 0)),
                        )
                        for c in list(CHANNEL_ORDER) + sorted(set(chans) - set(CHANNEL_ORDER))
                    ],
                    series=series,
                    recv_series=l.get("recv_series", []),
                    channel_series=l.get("channel_series", {}) or {},
                    series_bin_s=float(l.get("series_bin_s", 1.0)),
                )
            )
    return LinkReport(Path(run), agents, rows)


def _fmt_bytes(n: float) -> str:
    from mcnd.net.links import format_bytes

    return format_bytes(n)


def format_tables(rep: LinkReport) -> str:
    """Text tables: per link, bytes by channel; then rates against the budget."""
    out = [f"run {rep.run}: agents {', '.join(map(str, rep.agents))}", ""]
    for l in rep.links:
        budget = "unlimited" if l.budget_Bps is None else f"{_fmt_bytes(l.budget_Bps)}/s"
        out.append(
            f"link {l.src} -> {l.dst}  (budget {budget}, burst {_fmt_bytes(l.burst_bytes)}, {l.duration_s:.1f} s)"
        )
        out.append(f"  {'channel':<9}{'sent':>12}{'msgs':>7}{'received':>12}{'msgs':>7}")
        for c in l.channels:
            out.append(
                f"  {c.channel:<9}{_fmt_bytes(c.sent_bytes):>12}{c.sent_msgs:>7}"
                f"{_fmt_bytes(c.recv_bytes):>12}{c.recv_msgs:>7}"
            )
        out.append(
            f"  {'total':<9}{_fmt_bytes(l.sent_bytes):>12}{'':>7}{_fmt_bytes(l.recv_bytes):>12}"
        )
        out.append("")
    out.append("rates (sender side)")
    hdr = f"  {'link':<9}{'budget/s':>11}{'avg/s':>11}{'peak 1s':>11}{'peak 5s':>11}{'bound 5s':>11}{'deferred':>11}{'abandoned':>11}  ok"
    out.append(hdr)
    for l in rep.links:
        b = "-" if l.budget_Bps is None else _fmt_bytes(l.budget_Bps)
        bound = "-" if l.bound_5s_bytes is None else _fmt_bytes(l.bound_5s_bytes)
        ok = {None: "-", True: "yes", False: "NO"}[l.within_budget]
        out.append(
            f"  {f'{l.src}->{l.dst}':<9}{b:>11}{_fmt_bytes(l.avg_Bps):>11}{_fmt_bytes(l.peak_1s_Bps):>11}"
            f"{_fmt_bytes(l.peak_5s_bytes):>11}{bound:>11}{_fmt_bytes(l.deferred_bytes):>11}"
            f"{_fmt_bytes(l.abandoned_bytes):>11}  {ok}"
        )
    return "\n".join(out)


def format_totals(rep: LinkReport) -> str:
    """One line per directed link: total sent, by channel, deferred, budget adherence."""
    out = ["per-link totals (sender side):"]
    for l in rep.links:
        per = ", ".join(
            f"{c.channel} {_fmt_bytes(c.sent_bytes)}" for c in l.channels if c.sent_bytes
        )
        ok = {None: "", True: "  within budget", False: "  OVER BUDGET"}[l.within_budget]
        out.append(
            f"  {l.src} -> {l.dst}: {_fmt_bytes(l.sent_bytes)} ({per or 'nothing'});"
            f" avg {_fmt_bytes(l.avg_Bps)}/s, peak 1 s {_fmt_bytes(l.peak_1s_Bps)}/s,"
            f" deferred {_fmt_bytes(l.deferred_bytes)}{ok}"
        )
    return "\n".join(out)


def write_plots(rep: LinkReport, out_dir: str | Path, bin_s: float = 1.0) -> list[Path]:
    """One PNG per directed link: sent and received bytes/s over time, the budget as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for l in rep.links:
        fig, ax = plt.subplots(figsize=(7, 3.2))
        t_end, b = l.duration_s, l.plot_bin_s(bin_s)
        for series, label in (
            (l.series, f"sent {l.src} -> {l.dst}"),
            (l.recv_series, f"received {l.dst} -> {l.src}"),
        ):
            x, y = binned_rate(series, b, t_end)
            if x:
                ax.step(x, [v / 1e3 for v in y], where="mid", label=label)
        if l.budget_Bps is not None:
            ax.axhline(l.budget_Bps / 1e3, color="k", linestyle="--", linewidth=1, label="budget")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"kB/s ({b:g} s bins)")
        ax.set_title(f"link {l.src} -> {l.dst}")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out_dir / f"link_{l.src}_to_{l.dst}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
