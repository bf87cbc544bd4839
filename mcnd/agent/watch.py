"""`mcnd status --watch`: a table of the live agents, refreshed from their stats messages.

Rates are the change of each link's sent bytes between two stats messages
of the same agent (the stats carry cumulative counters and the agent's
clock), so they need no clock agreement between machines.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LinkRate:
    peer: int
    Bps: float | None  # None until two samples exist
    budget_Bps: float
    by_channel: dict[str, float] = field(default_factory=dict)  # Bps per channel


@dataclass
class AgentRow:
    agent: int
    state: str
    frame: int
    n_frames: int
    keyframes: int
    fps: float
    tracking: str
    component: list[int]
    peers: list[int]
    links: list[LinkRate]
    has_stats: bool


class Watch:
    """Keeps the previous stats of each agent to turn counters into rates."""

    def __init__(self):
        self._prev: dict[int, object] = {}

    def rows(self, live: list) -> list[AgentRow]:
        """AgentRows from mcnd.agent.launch.AgentLive records (stats may be None)."""
        out = []
        for a in live:
            s = a.stats
            if s is None:
                out.append(AgentRow(a.agent, "alive", 0, 0, 0, 0.0, "", [], [], [], False))
                continue
            prev = self._prev.get(a.agent)
            dt = (s.t_s - prev.t_s) if prev is not None else 0.0
            before = {l.peer: l for l in prev.links} if prev is not None and dt > 0 else {}
            links = []
            for l in s.links:
                p = before.get(l.peer)
                rate, chans = None, {}
                if p is not None:
                    rate = max(0.0, (l.sent_bytes - p.sent_bytes) / dt)
                    pc = {c.channel: c.sent_bytes for c in p.channels}
                    chans = {
                        c.channel: max(0.0, (c.sent_bytes - pc.get(c.channel, 0)) / dt)
                        for c in l.channels
                    }
                links.append(LinkRate(l.peer, rate, l.budget_Bps, chans))
            if prev is None or dt > 0:
                self._prev[a.agent] = s
            out.append(
                AgentRow(
                    a.agent,
                    s.state or "running",
                    s.frame,
                    s.n_frames,
                    s.keyframes,
                    s.fps,
                    s.tracking,
                    list(s.component),
                    sorted(l.peer for l in s.links),
                    links,
                    True,
                )
            )
        return out


def _kB(v: float | None) -> str:
    return "-" if v is None else f"{v / 1e3:.1f}"


def render(rows: list[AgentRow], swarm: str, t: str = "") -> str:
    """The table as text (one line an agent, then one line a link)."""
    head = f"swarm {swarm!r}: {len(rows)} live agent(s)" + (f"   {t}" if t else "")
    lines = [
        head,
        f"{'agent':>5}  {'state':<9} {'frame':>11} {'KF':>4} {'fps':>5} {'track':<5}"
        f" {'peers':<8} {'global frame with':<18}",
    ]
    for r in rows:
        if not r.has_stats:
            lines.append(f"{r.agent:>5}  {'alive':<9} (no stats yet)")
            continue
        frame = f"{r.frame}/{r.n_frames}" if r.n_frames else str(r.frame)
        comp = ",".join(map(str, r.component)) if len(r.component) > 1 else "own frame"
        peers = ",".join(map(str, r.peers)) or "-"
        lines.append(
            f"{r.agent:>5}  {r.state:<9} {frame:>11} {r.keyframes:>4} {r.fps:>5.1f}"
            f" {r.tracking or '-':<5} {peers:<8} {comp:<18}"
        )
        for l in r.links:
            budget = "unlimited" if l.budget_Bps >= 1e14 else f"{l.budget_Bps / 1e3:.0f} kB/s"
            share = (
                f" ({100 * l.Bps / l.budget_Bps:.0f} %)"
                if l.Bps is not None and l.budget_Bps < 1e14
                else ""
            )
            top = sorted(((v, c) for c, v in l.by_channel.items() if v > 0), reverse=True)[:3]
            chans = ", ".join(f"{c} {v / 1e3:.1f}" for v, c in top)
            lines.append(
                f"{'':>7}-> {l.peer}: {_kB(l.Bps)} kB/s of {budget}{share}"
                + (f"  [{chans}]" if chans else "")
            )
    return "\n".join(lines)
