"""Dropped incoming traffic: counted per peer and reason, logged at a bounded rate.

A broken or hostile sender can put thousands of bad messages a second on an
agent's keys; one warning each would flood the log (and the disk) faster
than the traffic itself. `DropLog.note` counts every dropped message by
peer and reason (the decoder's `protocol.errors.REASONS` and the link's
own, see `mcnd.net.links.LINK_REASONS`) and logs

- the first drop of a peer at once (one line, with the reason and detail),
- then at most one summary line per peer per `interval_s` ("dropped 812
  messages from agent 9 in the last 10.0 s: zstd 700, too_large 112;
  last: ..."),
- and at most `max_lines` peer lines per interval in all; peers beyond that
  keep their counts pending for the next interval and get one shared line.

`flush()` prints what is due without a new drop (the daemon's report loop
calls it through `Links.report`). Peer None stands for traffic that names
no agent (a key that does not parse, a query that does not parse).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

DEFAULT_INTERVAL_S = 10.0
DEFAULT_MAX_LINES = 8
DEFAULT_MAX_PEERS = 1024


@dataclass
class _PeerDrops:
    total: dict[str, int] = field(default_factory=dict)
    pending: dict[str, int] = field(default_factory=dict)
    last_detail: str = ""
    last_line: float = -math.inf


class DropLog:
    """Counts of dropped messages per (peer, reason) and their rate-limited log lines."""

    def __init__(
        self,
        agent: int,
        logger: logging.Logger | None = None,
        interval_s: float = DEFAULT_INTERVAL_S,
        max_lines: int = DEFAULT_MAX_LINES,
        max_peers: int = DEFAULT_MAX_PEERS,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.agent = agent
        self.log = logger or logging.getLogger("mcnd.net.drops")
        self.interval_s = float(interval_s)
        self.max_lines = int(max_lines)
        self.max_peers = int(max_peers)
        self.clock = clock
        self._peers: dict[int | None, _PeerDrops] = {}
        self._lock = threading.Lock()
        self._window = -math.inf
        self._lines = 0
        self.lines_logged = 0

    def note(self, peer: int | None, reason: str, detail: str = "") -> None:
        """Count one dropped message from `peer` (None: no agent) for `reason`."""
        now = self.clock()
        with self._lock:
            if peer not in self._peers and len(self._peers) >= self.max_peers:
                peer = None  # a flood of made-up agent ids is one sender here
            p = self._peers.setdefault(peer, _PeerDrops())
            p.total[reason] = p.total.get(reason, 0) + 1
            p.pending[reason] = p.pending.get(reason, 0) + 1
            p.last_detail = str(detail)[:160]
            due = now - p.last_line >= self.interval_s
        if due:
            self.flush()

    def flush(self) -> None:
        """Log the summaries that are due (at most one line per peer per interval)."""
        now = self.clock()
        lines: list[str] = []
        with self._lock:
            if now - self._window >= self.interval_s:
                self._window, self._lines = now, 0
            due = sorted(
                (
                    (p.last_line, k)
                    for k, p in self._peers.items()
                    if p.pending and now - p.last_line >= self.interval_s
                ),
                key=lambda x: x[0],
            )
            held_back = 0
            for _, k in due:
                if self._lines >= self.max_lines:
                    held_back += 1
                    continue
                p = self._peers[k]
                lines.append(self._line(k, p, now))
                p.pending, p.last_line = {}, now
                self._lines += 1
            if held_back and self._lines == self.max_lines:
                lines.append(
                    f"agent {self.agent}: more senders' messages are being dropped;"
                    f" their summaries follow within {self.interval_s:.0f} s"
                )
                self._lines += 1  # once per window
            self.lines_logged += len(lines)
        for line in lines:
            self.log.warning("%s", line)

    def _line(self, peer: int | None, p: _PeerDrops, now: float) -> str:
        who = "senders with no agent id" if peer is None else f"agent {peer}"
        n = sum(p.pending.values())
        reasons = ", ".join(f"{r} {c}" for r, c in sorted(p.pending.items(), key=lambda x: -x[1]))
        since = "" if math.isinf(p.last_line) else f" in the last {now - p.last_line:.1f} s"
        what = "a bad message" if n == 1 else f"{n} bad messages"
        return f"agent {self.agent}: dropped {what} from {who}{since}: {reasons}; last: {p.last_detail}"

    def counts(self, peer: int | None) -> dict[str, int]:
        """Messages dropped from `peer` so far, by reason."""
        with self._lock:
            p = self._peers.get(peer)
            return dict(sorted(p.total.items())) if p is not None else {}

    def peers(self) -> list[int | None]:
        with self._lock:
            return list(self._peers)
