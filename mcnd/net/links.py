"""Bandwidth-metered links: one Link per remote agent, a token bucket, priorities, counters.

Zenoh's Python API exposes no byte counters, so every byte mcnd sends to a
peer goes through that peer's Link, which

- counts bytes "on the wire" by channel, sent and received: payload +
  attachment + WIRE_OVERHEAD_BYTES per message (a fixed estimate of the
  zenoh frame and TCP/IP headers of one message; zenoh's own keep-alives,
  declarations and liveliness traffic are not counted);
- fragments a payload into chunks of at most `chunk_bytes` (each a zenoh
  message whose 8-byte attachment says which message and chunk it is), so a
  large weight delta never needs more than one chunk of budget at once and
  urgent messages can go between its chunks;
- holds a token bucket (rate, burst): a chunk is sent only when the bucket
  holds its wire size, so the bytes sent in any window of T seconds are at
  most rate * T + burst;
- drains one send queue by priority (control > pose > loop > desc >
  weights, FIFO within a class) from its own sender thread. A send that does
  not fit waits in the queue, never dropped: the bytes that had to wait are
  counted as deferred. A producer that has a coarser form chooses it from
  the link's `rate` and `backlog_s()` (the daemon answers with a float16
  full snapshot when a float32 one could not cross within a weights period). When the peer vanishes, `down()` abandons the
  queued sends (counted) and ends pending replies so nothing stalls.

Rates are bytes per second: `parse_rate("250kB/s")`, sizes `parse_size("64kB")`.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcnd.errors import InputError
from mcnd.fileio import write_atomic
from mcnd.net.transport import CHANNEL_PRIORITY, CHANNELS, Message, Request, Transport

# Per-message bytes counted beyond payload and attachment: a zenoh frame
# header with its sequence number and key id (~8-16 B) plus one TCP/IP
# segment header (IPv4 20 B + TCP 32 B with timestamps): 64 B.
WIRE_OVERHEAD_BYTES = 64
CHUNK_HEADER = struct.Struct("<IHH")  # message id, chunk index, chunk count
DEFAULT_CHUNK_BYTES = 16_000
REASSEMBLY_TIMEOUT_S = 120.0
SERIES_MIN_DT_S = 0.02

_UNITS = {
    "": 1.0,
    "b": 1.0,
    "kb": 1e3,
    "kib": 1024.0,
    "mb": 1e6,
    "mib": 1024.0**2,
    "gb": 1e9,
    "gib": 1024.0**3,
    "kbit": 1e3 / 8,
    "mbit": 1e6 / 8,
    "gbit": 1e9 / 8,
}
_SPEC = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([a-zA-Z]*)\s*$")


def _parse(text: str, where: str, rate: bool) -> float:
    s = str(text).strip()
    if rate and s.lower() in ("inf", "none", "unlimited"):
        return math.inf
    if rate:
        for suffix in ("/s", "ps"):
            if s.lower().endswith(suffix):
                s = s[: -len(suffix)]
                break
    m = _SPEC.match(s)
    unit = m.group(2).lower() if m else None
    if unit is not None and unit.endswith("bits"):
        unit = unit[:-1]
    if m is None or unit not in _UNITS:
        example = "250kB/s, 1MB/s, 2Mbit/s or 100000 (bytes/s)" if rate else "64kB, 1MiB or 65536"
        raise InputError(where, f"cannot read {text!r}; write e.g. {example}")
    v = float(m.group(1)) * _UNITS[unit]
    if not math.isfinite(v) or v <= 0:
        raise InputError(where, f"{text!r} must be positive")
    return v


def parse_rate(text: str | float, where: str = "--budget") -> float:
    """Bytes per second from '250kB/s', '1MB/s', '2Mbit/s', '100000'; 'unlimited' -> inf."""
    if isinstance(text, int | float) and not isinstance(text, bool):
        return _parse(repr(float(text)), where, True)
    return _parse(text, where, True)


def parse_size(text: str | float, where: str = "--burst") -> float:
    """Bytes from '64kB', '1MiB', '65536'."""
    if isinstance(text, int | float) and not isinstance(text, bool):
        return _parse(repr(float(text)), where, False)
    return _parse(text, where, False)


def parse_peer_budgets(
    items: list[str], where: str = "net.peer_budgets"
) -> dict[int, tuple[float, float | None]]:
    """Per-peer overrides 'AGENT=RATE[@BURST]' (e.g. '2=100kB/s@32kB') -> {agent: (rate, burst)}."""
    out: dict[int, tuple[float, float | None]] = {}
    for item in items:
        peer, sep, spec = str(item).partition("=")
        if not sep or not peer.strip().isdigit():
            raise InputError(where, f"expected AGENT=RATE[@BURST], got {item!r}")
        rate_s, _, burst_s = spec.partition("@")
        out[int(peer)] = (
            parse_rate(rate_s, where),
            parse_size(burst_s, where) if burst_s else None,
        )
    return out


def format_bytes(n: float) -> str:
    """'12.3 kB' style (decimal units)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


class TokenBucket:
    """rate bytes/s refill up to `burst` bytes; starts full. Pure arithmetic on a given clock."""

    def __init__(self, rate_Bps: float, burst_bytes: float, now: float):
        if not rate_Bps > 0 or not burst_bytes > 0:
            raise ValueError("rate and burst must be positive")
        self.rate = float(rate_Bps)
        self.burst = float(burst_bytes)
        self.tokens = self.burst
        self.t = now

    def refill(self, now: float) -> None:
        if now > self.t:
            if math.isinf(self.rate):
                self.tokens = self.burst
            else:
                self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now

    def wait_time(self, n: float, now: float) -> float:
        """Seconds from `now` until `n` bytes fit (n must not exceed the burst)."""
        if n > self.burst:
            raise ValueError(f"{n} bytes can never fit a burst of {self.burst}")
        self.refill(now)
        if self.tokens >= n - 1e-6:  # float slack: a wait of exactly the computed time fits
            return 0.0
        return (n - self.tokens) / self.rate

    def take(self, n: float, now: float) -> bool:
        """Consume n bytes if they fit now."""
        if self.wait_time(n, now) > 0:
            return False
        self.tokens -= n
        return True


@dataclass
class ChannelCounters:
    sent_bytes: int = 0
    sent_msgs: int = 0
    recv_bytes: int = 0
    recv_msgs: int = 0


@dataclass
class _Outgoing:
    channel: str
    chunks: list[tuple[bytes, bytes]]
    deliver: Callable[[bytes, bytes], None]
    finish: Callable[[], None] | None
    enqueued: float
    deadline: float = math.inf
    next: int = 0
    deferred_chunk: int = -1

    def wire(self, i: int) -> int:
        p, a = self.chunks[i]
        return len(p) + len(a) + WIRE_OVERHEAD_BYTES

    def remaining_bytes(self) -> int:
        return sum(self.wire(i) for i in range(self.next, len(self.chunks)))


@dataclass
class _Partial:
    parts: list[bytes | None]
    started: float
    have: int = 0


@dataclass
class LinkTotals:
    """Snapshot of one link's counters (what links.json holds per link)."""

    local: int
    remote: int
    budget_Bps: float
    burst_bytes: float
    state: str
    sent_bytes: int
    recv_bytes: int
    deferred_bytes: int
    abandoned_bytes: int
    expired_bytes: int
    queued_bytes: int
    max_queued_bytes: int
    max_delay_s: float
    incomplete_msgs: int
    send_errors: int
    channels: dict[str, ChannelCounters]
    series: list[list[float]]
    recv_series: list[list[float]]
    channel_series: dict[str, list[list[float]]] = field(default_factory=dict)  # sent, by channel

    def to_json(self) -> dict:
        return {
            "budget_Bps": None if math.isinf(self.budget_Bps) else self.budget_Bps,
            "burst_bytes": self.burst_bytes,
            "state": self.state,
            "sent_bytes": self.sent_bytes,
            "recv_bytes": self.recv_bytes,
            "deferred_bytes": self.deferred_bytes,
            "abandoned_bytes": self.abandoned_bytes,
            "expired_bytes": self.expired_bytes,
            "queued_bytes": self.queued_bytes,
            "max_queued_bytes": self.max_queued_bytes,
            "max_delay_s": round(self.max_delay_s, 4),
            "incomplete_msgs": self.incomplete_msgs,
            "send_errors": self.send_errors,
            "overhead_per_msg_bytes": WIRE_OVERHEAD_BYTES,
            "channels": {c: vars(v).copy() for c, v in self.channels.items()},
            "series": self.series,
            "recv_series": self.recv_series,
            "channel_series": self.channel_series,
        }


class Link:
    """The metered, prioritised, budgeted path from this agent to one remote agent."""

    def __init__(
        self,
        transport: Transport,
        local: int,
        remote: int,
        rate_Bps: float,
        burst_bytes: float,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        t0: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.transport = transport
        self.local, self.remote = local, remote
        self.clock = clock
        self.t0 = clock() if t0 is None else t0
        self.rate = float(rate_Bps)
        self.burst = float(burst_bytes)
        if self.burst < WIRE_OVERHEAD_BYTES + CHUNK_HEADER.size + 256:
            raise InputError("--burst", f"burst {burst_bytes:.0f} B is too small (min 1 kB)")
        payload_room = int(self.burst) - WIRE_OVERHEAD_BYTES - CHUNK_HEADER.size
        self.chunk_bytes = max(256, min(int(chunk_bytes), payload_room))
        self.bucket = TokenBucket(self.rate, self.burst, clock())
        self.counters = {c: ChannelCounters() for c in CHANNELS}
        self._heap: list[tuple[int, int, _Outgoing]] = []
        self._seq = itertools.count()
        self._msg_ids = itertools.count(1)
        self._partials: dict[tuple[str, int], _Partial] = {}
        self._cond = threading.Condition()
        self._up = True
        self._stop = False
        self.deferred_bytes = 0
        self.abandoned_bytes = 0
        self.expired_bytes = 0
        self.max_queued_bytes = 0
        self.max_delay_s = 0.0
        self.incomplete_msgs = 0
        self.send_errors = 0
        self._sent_total = 0
        self._recv_total = 0
        self.series: list[list[float]] = [[0.0, 0]]
        self.recv_series: list[list[float]] = [[0.0, 0]]
        self.channel_series: dict[str, list[list[float]]] = {c: [[0.0, 0]] for c in CHANNELS}
        self._thread = threading.Thread(
            target=self._run, name=f"link-{local}-{remote}", daemon=True
        )
        self._thread.start()

    # ---- sending -------------------------------------------------------
    def _split(self, payload: bytes) -> list[tuple[bytes, bytes]]:
        mid = next(self._msg_ids) & 0xFFFFFFFF
        n = max(1, math.ceil(len(payload) / self.chunk_bytes))
        if n > 0xFFFF:
            raise ValueError(f"message of {len(payload)} B needs more than 65535 chunks")
        view = memoryview(payload)
        return [
            (
                bytes(view[i * self.chunk_bytes : (i + 1) * self.chunk_bytes]),
                CHUNK_HEADER.pack(mid, i, n),
            )
            for i in range(n)
        ]

    def _enqueue(self, item: _Outgoing) -> bool:
        with self._cond:
            if not self._up or self._stop:
                self.abandoned_bytes += item.remaining_bytes()
                up = False
            else:
                heapq.heappush(self._heap, (CHANNEL_PRIORITY[item.channel], next(self._seq), item))
                self.max_queued_bytes = max(self.max_queued_bytes, self._queued_locked())
                self._cond.notify_all()
                up = True
        if not up and item.finish is not None:
            item.finish()
        return up

    def send(self, channel: str, key: str, payload: bytes) -> bool:
        """Queue `payload` for `key` on `channel`; False (counted abandoned) when the link is down."""
        if channel not in CHANNEL_PRIORITY:
            raise ValueError(f"unknown channel {channel!r}")
        put = self.transport.put

        def deliver(p: bytes, a: bytes) -> None:
            put(key, p, a, channel)

        return self._enqueue(_Outgoing(channel, self._split(payload), deliver, None, self.clock()))

    def reply(self, request: Request, channel: str, key: str, payload: bytes) -> bool:
        """Queue the answer to `request` (chunked replies, then the final)."""
        try:
            timeout = float(request.params.get("timeout_s", "inf"))
        except ValueError:
            timeout = math.inf
        now = self.clock()
        item = _Outgoing(
            channel,
            self._split(payload),
            lambda p, a: request.reply(key, p, a),
            request.finish,
            now,
            deadline=now + timeout,
        )
        return self._enqueue(item)

    def request(
        self, key: str, params: dict[str, str], channel: str = "weights", timeout_s: float = 60.0
    ) -> Iterator[bytes]:
        """Ask the peer's queryable `key`; yields each complete reply payload.

        The query itself is a control message and waits for the budget like
        any other; replies are counted on `channel` as received.
        """
        params = {**params, "timeout_s": f"{timeout_s:g}"}
        sel = key + "?" + ";".join(f"{k}={v}" for k, v in params.items())
        go = threading.Event()
        item = _Outgoing(
            "control", [(sel.encode(), b"")], lambda p, a: go.set(), go.set, self.clock()
        )
        if not self._enqueue(item):
            return
        go.wait()
        if not self._up:
            return
        for msg in self.transport.request(key, params, timeout_s=timeout_s, channel=channel):
            out = self.receive(channel, msg)
            if out is not None:
                yield out

    def _queued_locked(self) -> int:
        return sum(it.remaining_bytes() for _, _, it in self._heap)

    def backlog_bytes(self) -> int:
        with self._cond:
            return self._queued_locked()

    def backlog_s(self) -> float:
        """Seconds the queued bytes need at the link's rate."""
        return 0.0 if math.isinf(self.rate) else self.backlog_bytes() / self.rate

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not self._heap:
                    self._cond.wait()
                if self._stop:
                    return
                _, _, item = self._heap[0]
                now = self.clock()
                if now > item.deadline:
                    heapq.heappop(self._heap)
                    self.expired_bytes += item.remaining_bytes()
                    finish, chunk = item.finish, None
                else:
                    n = item.wire(item.next)
                    wait = self.bucket.wait_time(n, now)
                    if wait > 0:
                        if item.deferred_chunk != item.next:
                            item.deferred_chunk = item.next
                            self.deferred_bytes += n
                        self._cond.wait(wait)  # a more urgent send may arrive meanwhile
                        continue
                    self.bucket.take(n, now)
                    i = item.next
                    item.next += 1
                    chunk = item.chunks[i]
                    finish = None
                    if item.next == len(item.chunks):
                        heapq.heappop(self._heap)
                        finish = item.finish
                        self.max_delay_s = max(self.max_delay_s, now - item.enqueued)
            if chunk is not None:
                try:
                    item.deliver(*chunk)
                except Exception:
                    with self._cond:
                        self.send_errors += 1
                else:
                    self._count_sent(item.channel, n, first=(i == 0))
            if finish is not None:
                try:
                    finish()
                except Exception:
                    pass

    def _count_sent(self, channel: str, n: int, first: bool) -> None:
        with self._cond:
            c = self.counters[channel]
            c.sent_bytes += n
            c.sent_msgs += 1 if first else 0
            self._sent_total += n
            t = self.clock() - self.t0
            _append(self.series, t, self._sent_total)
            _append(self.channel_series[channel], t, c.sent_bytes)

    # ---- receiving -----------------------------------------------------
    def receive(self, channel: str, msg: Message) -> bytes | None:
        """Count one received chunk; the complete payload once its last chunk is in."""
        n = len(msg.payload) + len(msg.attachment or b"") + WIRE_OVERHEAD_BYTES
        now = self.clock()
        with self._cond:
            c = self.counters[channel]
            c.recv_bytes += n
            self._recv_total += n
            _append(self.recv_series, now - self.t0, self._recv_total)
            att = msg.attachment or b""
            if len(att) != CHUNK_HEADER.size:
                self.incomplete_msgs += 1  # not from an mcnd link
                return None
            mid, idx, count = CHUNK_HEADER.unpack(att)
            if count == 0 or idx >= count:
                self.incomplete_msgs += 1
                return None
            if idx == 0:
                c.recv_msgs += 1
            if count == 1:
                return msg.payload
            key = (msg.key, mid)
            part = self._partials.get(key)
            if part is None or len(part.parts) != count:
                part = self._partials[key] = _Partial([None] * count, now)
            if part.parts[idx] is None:
                part.parts[idx] = msg.payload
                part.have += 1
            if part.have < count:
                self._expire_partials(now)
                return None
            del self._partials[key]
            return b"".join(p for p in part.parts if p is not None)

    def count_received(self, channel: str, nbytes: int, new_msg: bool = True) -> None:
        """Count bytes received outside `receive` (an incoming query)."""
        with self._cond:
            c = self.counters[channel]
            c.recv_bytes += nbytes + WIRE_OVERHEAD_BYTES
            c.recv_msgs += 1 if new_msg else 0
            self._recv_total += nbytes + WIRE_OVERHEAD_BYTES
            _append(self.recv_series, self.clock() - self.t0, self._recv_total)

    def _expire_partials(self, now: float) -> None:
        for k in [k for k, p in self._partials.items() if now - p.started > REASSEMBLY_TIMEOUT_S]:
            del self._partials[k]
            self.incomplete_msgs += 1

    # ---- lifetime ------------------------------------------------------
    @property
    def is_up(self) -> bool:
        return self._up

    def down(self) -> None:
        """The peer is gone: abandon what is queued (counted), end pending replies."""
        with self._cond:
            self._up = False
            items = [it for _, _, it in self._heap]
            self._heap.clear()
            self.abandoned_bytes += sum(it.remaining_bytes() for it in items)
            self.incomplete_msgs += len(self._partials)
            self._partials.clear()
            self._cond.notify_all()
        for it in items:
            if it.finish is not None:
                try:
                    it.finish()
                except Exception:
                    pass

    def up(self) -> None:
        with self._cond:
            self._up = True

    def shutdown(self) -> None:
        self.down()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def flush(self, timeout_s: float) -> bool:
        """Wait until the queue is empty (True) or timeout_s passes (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cond:
                if not self._heap:
                    return True
            time.sleep(0.02)
        with self._cond:
            return not self._heap

    def totals(self) -> LinkTotals:
        with self._cond:
            return LinkTotals(
                local=self.local,
                remote=self.remote,
                budget_Bps=self.rate,
                burst_bytes=self.burst,
                state="up" if self._up else "down",
                sent_bytes=self._sent_total,
                recv_bytes=self._recv_total,
                deferred_bytes=self.deferred_bytes,
                abandoned_bytes=self.abandoned_bytes,
                expired_bytes=self.expired_bytes,
                queued_bytes=self._queued_locked(),
                max_queued_bytes=self.max_queued_bytes,
                max_delay_s=self.max_delay_s,
                incomplete_msgs=self.incomplete_msgs,
                send_errors=self.send_errors,
                channels={c: ChannelCounters(**vars(v)) for c, v in self.counters.items()},
                series=[list(p) for p in self.series],
                recv_series=[list(p) for p in self.recv_series],
                channel_series={
                    c: [list(p) for p in s] for c, s in self.channel_series.items() if len(s) > 1
                },
            )


def _append(series: list[list[float]], t: float, total: int) -> None:
    """Cumulative series: one point per send, merged when closer than SERIES_MIN_DT_S."""
    t = round(t, 4)
    if len(series) >= 2 and t - series[-2][0] < SERIES_MIN_DT_S:
        series[-1] = [t, total]
    else:
        series.append([t, total])


@dataclass
class Links:
    """This agent's links, one per remote agent, created on first use."""

    transport: Transport
    local: int
    rate_Bps: float
    burst_bytes: float
    overrides: dict[int, tuple[float, float | None]] = field(default_factory=dict)
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self):
        self.t0 = self.clock()
        self._links: dict[int, Link] = {}
        self._lock = threading.Lock()

    def get(self, remote: int) -> Link:
        with self._lock:
            link = self._links.get(remote)
            if link is None:
                rate, burst = self.overrides.get(remote, (self.rate_Bps, None))
                link = Link(
                    self.transport,
                    self.local,
                    remote,
                    rate,
                    burst if burst is not None else self.burst_bytes,
                    self.chunk_bytes,
                    t0=self.t0,
                    clock=self.clock,
                )
                self._links[remote] = link
            return link

    def all(self) -> list[Link]:
        with self._lock:
            return [self._links[k] for k in sorted(self._links)]

    def report(self, agent: int | None = None) -> dict:
        """The links.json document."""
        return {
            "agent": self.local if agent is None else agent,
            "t_s": round(self.clock() - self.t0, 3),
            "overhead_per_msg_bytes": WIRE_OVERHEAD_BYTES,
            "links": {str(l.remote): l.totals().to_json() for l in self.all()},
        }

    def close(self) -> None:
        for l in self.all():
            l.shutdown()


def write_json_atomic(path: str | Path, doc: dict) -> None:
    """Write JSON to path via a temporary file and rename (readers never see half a file)."""
    write_atomic(path, json.dumps(doc, indent=1).encode())
