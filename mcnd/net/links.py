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
- reassembles what it receives within bounds (see "Receiving" below);
- drains one send queue by priority (control > pose > loop > desc >
  weights, FIFO within a class) from its own sender thread. A send that does
  not fit waits in the queue, never dropped: the bytes that had to wait are
  counted as deferred. A producer that has a coarser form chooses it from
  the link's `rate` and `backlog_s()` (the daemon answers with a float16
  full snapshot when a float32 one could not cross within a weights period). When the peer vanishes, `down()` abandons the
  queued sends (counted) and ends pending replies so nothing stalls. Once this
  agent is stopping (`stopping()`: a signal, the end of its run), what a peer's
  leaving abandons is counted apart (`stop_abandoned_bytes`,
  `stop_incomplete_msgs`): a swarm stopped at once cannot deliver what was in
  flight at that moment (a metered queue needs backlog / rate seconds, the peer
  leaves after its own 1 s flush); `abandoned_bytes` and `incomplete_msgs` count
  only what a peer's leaving lost while this agent ran.

Receiving never trusts the chunk attachment (protocol/SPEC.md, "Chunk
framing"): a message's chunks are kept in a dict as they arrive (a header
claiming 65535 chunks allocates nothing), a declared count above what the
channel's size limit allows is dropped at once, and `ReassemblyLimits`
bounds the partial messages per link (count and bytes), the bytes held over
all links (a `ReassemblyPool` the `Links` share) and how long a partial
message may go without a new chunk. Every dropped message is counted in the
link's `drops` by reason (`LINK_REASONS`) and reported to the `DropLog`,
which logs at a bounded rate. `accept_seq` drops replayed sequence numbers.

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
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcnd.errors import InputError
from mcnd.fileio import write_atomic
from mcnd.net.droplog import DropLog
from mcnd.net.transport import CHANNEL_PRIORITY, CHANNELS, Message, Request, Transport
from protocol.codec import CHANNEL_MAX_BYTES, DEFAULT_MAX_BYTES

# Per-message bytes counted beyond payload and attachment: a zenoh frame
# header with its sequence number and key id (~8-16 B) plus one TCP/IP
# segment header (IPv4 20 B + TCP 32 B with timestamps): 64 B.
WIRE_OVERHEAD_BYTES = 64
CHUNK_HEADER = struct.Struct("<IHH")  # message id, chunk index, chunk count
DEFAULT_CHUNK_BYTES = 16_000
MIN_CHUNK_BYTES = 256  # a sender's smallest chunk: bounds the chunk count a channel allows
SERIES_MIN_DT_S = 0.02
# A cumulative series keeps every point of its last SERIES_RECENT_S seconds; older points are
# decimated to the last one of each (k b, (k + 1) b] bin of b = SERIES_BIN_S, b widened (x 5,
# then x 2) whenever more than SERIES_HIST_POINTS such points are held: bounded memory and
# links.json size in a long run. The worst windows (1 s, 5 s) are kept exactly as sends happen.
SERIES_RECENT_S = 10.0
SERIES_BIN_S = 1.0
SERIES_HIST_POINTS = 1024
PEAK_WINDOWS_S = (1.0, 5.0)
MiB = 1 << 20
DEFAULT_MAX_LINKS = 256
SEQ_WINDOW = 1024

#: Why the receiving side of a link dropped a message (counted in Link.drops).
LINK_REASONS = (
    "no_chunk_header",  # attachment is not the 8-byte chunk header: not from an mcnd link
    "bad_chunk_header",  # chunk count 0 or chunk index >= count
    "too_large",  # declared count or bytes beyond the channel's size limit
    "chunk_mismatch",  # a chunk of the same message id with a different count
    "duplicate_chunk",  # a chunk that was already received (the copy is ignored)
    "expired",  # no new chunk within the idle time
    "evicted",  # pushed out by newer partial messages over the per-link bounds
    "memory_full",  # the per-link or total reassembly memory is used up
    "abandoned",  # the peer left with the message incomplete
    "too_many_peers",  # a new sender beyond the Links' limit on remote agents
)


@dataclass(frozen=True)
class ReassemblyLimits:
    """What a receiver holds for messages whose chunks are still arriving.

    max_partials: partial messages per link; link_bytes: their bytes per link
    (the largest message, a weights reply, fits); total_bytes: over all
    links; idle_s: a partial message with no new chunk for this long is
    dropped (a slow link still delivers a chunk every chunk/rate seconds).
    """

    max_partials: int = 8
    link_bytes: int = DEFAULT_MAX_BYTES + 32 * MiB
    total_bytes: int = 512 * MiB
    idle_s: float = 30.0

    def __post_init__(self):
        if self.max_partials < 1 or self.link_bytes < 1 or self.total_bytes < 1:
            raise ValueError("reassembly limits must be positive")
        if not self.idle_s > 0:
            raise ValueError("reassembly idle time must be positive")


class ReassemblyPool:
    """Bytes held in partial messages over all links, against one limit (thread-safe)."""

    def __init__(self, limit_bytes: int):
        self.limit = int(limit_bytes)
        self.used = 0
        self.peak = 0
        self._lock = threading.Lock()

    def reserve(self, n: int) -> bool:
        with self._lock:
            if self.used + n > self.limit:
                return False
            self.used += n
            self.peak = max(self.peak, self.used)
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.used = max(0, self.used - n)


class SeqWindow:
    """Anti-replay: each sequence number is accepted once, within `size` of the highest seen.

    Out-of-order arrivals inside the window pass (two of the sender's threads
    may queue messages of one channel in the other order than their numbers).
    """

    def __init__(self, size: int = SEQ_WINDOW):
        self.size = int(size)
        self.top = -1
        self.seen = 0  # bit i: top - i was received

    def accept(self, seq: int) -> bool:
        if self.top < 0 or seq > self.top:
            shift = seq - self.top if self.top >= 0 else self.size
            self.seen = ((self.seen << min(shift, self.size)) | 1) & ((1 << self.size) - 1)
            self.top = seq
            return True
        off = self.top - seq
        if off >= self.size or self.seen >> off & 1:
            return False
        self.seen |= 1 << off
        return True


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
    count: int
    started: float
    touched: float
    parts: dict[int, bytes] = field(default_factory=dict)
    nbytes: int = 0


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
    drops: dict[str, int]
    partial_msgs: int
    partial_bytes: int
    channels: dict[str, ChannelCounters]
    series: list[list[float]]
    recv_series: list[list[float]]
    channel_series: dict[str, list[list[float]]] = field(default_factory=dict)  # sent, by channel
    # the most bytes sent within any 1 s / 5 s window, from every send (exact; the series
    # above are decimated past their last SERIES_RECENT_S seconds, to bins of at most
    # series_bin_s: the coarsest of the link's series, so rates binned by it are exact)
    max_1s_bytes: int = 0
    max_5s_bytes: int = 0
    series_bin_s: float = SERIES_BIN_S
    # by channel: the longest a message waited from its send to its last chunk, and the
    # bytes that had to wait for the budget (on a slow link urgent channels must not)
    channel_max_delay_s: dict[str, float] = field(default_factory=dict)
    channel_deferred_bytes: dict[str, int] = field(default_factory=dict)
    # what a peer's leaving abandoned once this agent was stopping (not in the two above)
    stop_abandoned_bytes: int = 0
    stop_incomplete_msgs: int = 0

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
            "stop_abandoned_bytes": self.stop_abandoned_bytes,
            "stop_incomplete_msgs": self.stop_incomplete_msgs,
            "send_errors": self.send_errors,
            "dropped": dict(self.drops),
            "partial_msgs": self.partial_msgs,
            "partial_bytes": self.partial_bytes,
            "overhead_per_msg_bytes": WIRE_OVERHEAD_BYTES,
            "channels": {c: vars(v).copy() for c, v in self.channels.items()},
            "max_1s_bytes": self.max_1s_bytes,
            "max_5s_bytes": self.max_5s_bytes,
            "series_bin_s": self.series_bin_s,
            "series": self.series,
            "recv_series": self.recv_series,
            "channel_series": self.channel_series,
            "channel_max_delay_s": {c: round(v, 4) for c, v in self.channel_max_delay_s.items()},
            "channel_deferred_bytes": dict(self.channel_deferred_bytes),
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
        limits: ReassemblyLimits | None = None,
        pool: ReassemblyPool | None = None,
        drop_log: DropLog | None = None,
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
        self.limits = limits or ReassemblyLimits()
        self.pool = pool or ReassemblyPool(self.limits.total_bytes)
        self.drop_log = drop_log
        self._partials: dict[tuple[str, int], _Partial] = {}
        self._held = 0
        self._next_expiry = -math.inf
        self.drops: dict[str, int] = {}
        self._seqs: dict[str, SeqWindow] = {}
        self._cond = threading.Condition()
        self._up = True
        self._stop = False
        self.deferred_bytes = 0
        self.abandoned_bytes = 0
        self._stopping = False  # this agent is stopping (see stopping())
        self.stop_abandoned_bytes = 0
        self.stop_incomplete_msgs = 0
        self.expired_bytes = 0
        self.max_queued_bytes = 0
        self.max_delay_s = 0.0
        self.channel_max_delay_s: dict[str, float] = {}
        self.channel_deferred_bytes: dict[str, int] = {}
        self.incomplete_msgs = 0
        self.send_errors = 0
        self._sent_total = 0
        self._recv_total = 0
        self.series = CumSeries(PEAK_WINDOWS_S)
        self.recv_series = CumSeries()
        self.channel_series: dict[str, CumSeries] = {c: CumSeries() for c in CHANNELS}
        self._thread: threading.Thread | None = None  # started by the first send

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
                self._abandon(item.remaining_bytes())
                up = False
            else:
                if self._thread is None:  # a link that only receives costs no thread
                    self._thread = threading.Thread(
                        target=self._run, name=f"link-{self.local}-{self.remote}", daemon=True
                    )
                    self._thread.start()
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
                            d = self.channel_deferred_bytes
                            d[item.channel] = d.get(item.channel, 0) + n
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
                        d = self.channel_max_delay_s
                        d[item.channel] = max(d.get(item.channel, 0.0), now - item.enqueued)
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
            self.series.append(t, self._sent_total)
            self.channel_series[channel].append(t, c.sent_bytes)

    # ---- receiving -----------------------------------------------------
    def receive(self, channel: str, msg: Message) -> bytes | None:
        """Count one received chunk; the complete payload once its last chunk is in.

        Whatever is wrong with the chunk framing drops the message (counted
        in `drops` by reason, reported to the drop log); nothing raises.
        """
        n = len(msg.payload) + len(msg.attachment or b"") + WIRE_OVERHEAD_BYTES
        now = self.clock()
        dropped: list[tuple[str, str]] = []
        out = None
        with self._cond:
            c = self.counters[channel]
            c.recv_bytes += n
            self._recv_total += n
            self.recv_series.append(now - self.t0, self._recv_total)
            att = msg.attachment or b""
            if len(att) != CHUNK_HEADER.size:
                self._drop(dropped, "no_chunk_header", f"{len(att)}-byte attachment on {msg.key}")
            else:
                mid, idx, count = CHUNK_HEADER.unpack(att)
                if count == 0 or idx >= count:
                    self._drop(dropped, "bad_chunk_header", f"chunk {idx} of {count}")
                else:
                    if idx == 0:
                        c.recv_msgs += 1
                    if count == 1:
                        out = msg.payload
                    else:
                        out = self._reassemble(channel, msg, mid, idx, count, now, dropped)
            if now >= self._next_expiry:
                self._expire_partials(now, dropped)
        self._report(dropped)
        return out

    def _reassemble(
        self,
        channel: str,
        msg: Message,
        mid: int,
        idx: int,
        count: int,
        now: float,
        dropped: list[tuple[str, str]],
    ) -> bytes | None:
        """Add chunk idx of message (key, mid) (lock held); the payload when it is complete."""
        max_msg = CHANNEL_MAX_BYTES.get(channel, DEFAULT_MAX_BYTES)
        if count > math.ceil(max_msg / MIN_CHUNK_BYTES):
            self._drop(dropped, "too_large", f"{channel} message declares {count} chunks")
            return None
        key = (msg.key, mid)
        part = self._partials.get(key)
        if part is not None and part.count != count:
            self._forget(key, dropped, "chunk_mismatch", f"message {mid}: {count} vs {part.count}")
            part = None
        if part is None:
            while len(self._partials) >= self.limits.max_partials:
                self._evict_oldest(dropped, "evicted")
            part = self._partials[key] = _Partial(count, now, now)
        if idx in part.parts:
            self.drops["duplicate_chunk"] = self.drops.get("duplicate_chunk", 0) + 1
            return None
        size = len(msg.payload)
        if part.nbytes + size > max_msg:
            self._forget(key, dropped, "too_large", f"{channel} message over {max_msg} B")
            return None
        while self._held + size > self.limits.link_bytes and len(self._partials) > 1:
            self._evict_oldest(dropped, "evicted", keep=key)
        if self._held + size > self.limits.link_bytes or not self.pool.reserve(size):
            self._forget(key, dropped, "memory_full", f"{self._held} B held on this link")
            return None
        part.parts[idx] = msg.payload
        part.nbytes += size
        part.touched = now
        self._held += size
        if len(part.parts) < count:
            return None
        del self._partials[key]
        self._held -= part.nbytes
        self.pool.release(part.nbytes)
        return b"".join(part.parts[i] for i in range(count))

    def _drop(
        self, dropped: list[tuple[str, str]], reason: str, detail: str, at_stop: bool = False
    ) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        if at_stop:
            self.stop_incomplete_msgs += 1
        else:
            self.incomplete_msgs += 1
        dropped.append((reason, detail))

    def _forget(
        self,
        key: tuple[str, int],
        dropped: list[tuple[str, str]],
        reason: str,
        detail: str,
        at_stop: bool = False,
    ) -> None:
        """Drop a partial message (lock held), releasing its bytes; at_stop: counted in
        stop_incomplete_msgs, not incomplete_msgs."""
        part = self._partials.pop(key, None)
        if part is not None:
            self._held -= part.nbytes
            self.pool.release(part.nbytes)
        self._drop(dropped, reason, detail, at_stop)

    def _evict_oldest(
        self, dropped: list[tuple[str, str]], reason: str, keep: tuple[str, int] | None = None
    ) -> None:
        key = min((k for k in self._partials if k != keep), key=lambda k: self._partials[k].touched)
        p = self._partials[key]
        self._forget(key, dropped, reason, f"message {key[1]} ({len(p.parts)}/{p.count} chunks)")

    def _expire_partials(self, now: float, dropped: list[tuple[str, str]]) -> None:
        self._next_expiry = now + min(1.0, self.limits.idle_s / 4)
        for k in [k for k, p in self._partials.items() if now - p.touched > self.limits.idle_s]:
            p = self._partials[k]
            self._forget(k, dropped, "expired", f"message {k[1]} ({len(p.parts)}/{p.count} chunks)")

    def _report(self, dropped: list[tuple[str, str]]) -> None:
        if self.drop_log is not None:
            for reason, detail in dropped:
                self.drop_log.note(self.remote, reason, detail)

    def accept_seq(self, channel: str, seq: int) -> bool:
        """False for a sequence number this link already took on `channel` (or one too old)."""
        with self._cond:
            w = self._seqs.get(channel)
            if w is None:
                w = self._seqs[channel] = SeqWindow()
            return w.accept(seq)

    def expire(self) -> None:
        """Drop partial messages idle past the limit (receive does it too, as traffic comes)."""
        dropped: list[tuple[str, str]] = []
        with self._cond:
            self._expire_partials(self.clock(), dropped)
        self._report(dropped)

    def count_received(self, channel: str, nbytes: int, new_msg: bool = True) -> None:
        """Count bytes received outside `receive` (an incoming query)."""
        with self._cond:
            c = self.counters[channel]
            c.recv_bytes += nbytes + WIRE_OVERHEAD_BYTES
            c.recv_msgs += 1 if new_msg else 0
            self._recv_total += nbytes + WIRE_OVERHEAD_BYTES
            self.recv_series.append(self.clock() - self.t0, self._recv_total)

    # ---- lifetime ------------------------------------------------------
    @property
    def is_up(self) -> bool:
        return self._up

    def down(self) -> None:
        """The peer is gone: abandon what is queued (counted), end pending replies.

        Partial messages it was sending are dropped, and its sequence numbers
        start afresh (a restarted peer counts from 1 again).
        """
        dropped: list[tuple[str, str]] = []
        with self._cond:
            self._up = False
            items = [it for _, _, it in self._heap]
            self._heap.clear()
            self._abandon(sum(it.remaining_bytes() for it in items))
            for k in list(self._partials):
                self._forget(k, dropped, "abandoned", f"message {k[1]}", at_stop=self._stopping)
            self._seqs.clear()
            self._cond.notify_all()
        for it in items:
            if it.finish is not None:
                try:
                    it.finish()
                except Exception:
                    pass

    def _abandon(self, nbytes: int) -> None:
        """Count queued bytes given up (lock held)."""
        if self._stopping:
            self.stop_abandoned_bytes += nbytes
        else:
            self.abandoned_bytes += nbytes

    def stopping(self) -> None:
        """This agent is stopping: from now on, what a peer's leaving abandons (queued
        sends, its partial messages) counts in stop_abandoned_bytes / stop_incomplete_msgs.
        Takes no lock (a signal handler may call it)."""
        self._stopping = True

    def up(self) -> None:
        """The peer (re)joined: sends flow again; its sequence numbers start afresh."""
        with self._cond:
            self._up = True
            self._seqs.clear()

    def shutdown(self) -> None:
        self.down()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout=5.0)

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

    def totals(self, series: bool = True) -> LinkTotals:
        """The link's counters; series=False: without the cumulative send / receive series
        (empty lists: the status and stats messages need only the counters, and the series
        grow by a point a send, so each copy costs more the longer the run)."""
        self.expire()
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
                drops=dict(sorted(self.drops.items())),
                partial_msgs=len(self._partials),
                partial_bytes=self._held,
                channels={c: ChannelCounters(**vars(v)) for c, v in self.counters.items()},
                series=self.series.points() if series else [],
                recv_series=self.recv_series.points() if series else [],
                channel_series={c: s.points() for c, s in self.channel_series.items() if len(s) > 1}
                if series
                else {},
                max_1s_bytes=self.series.peak(1.0),
                max_5s_bytes=self.series.peak(5.0),
                series_bin_s=max(
                    s.bin_s for s in (self.series, self.recv_series, *self.channel_series.values())
                ),
                channel_max_delay_s=dict(self.channel_max_delay_s),
                channel_deferred_bytes=dict(self.channel_deferred_bytes),
                stop_abandoned_bytes=self.stop_abandoned_bytes,
                stop_incomplete_msgs=self.stop_incomplete_msgs,
            )


class CumSeries:
    """A cumulative [[t_s, bytes], ...] series, a point per event (merged when closer than
    SERIES_MIN_DT_S), held bounded: every point of the last SERIES_RECENT_S seconds (a
    ring), before that the last point of each (k b, (k + 1) b] bin (b = `bin_s`, widened
    x 5 then x 2 to hold at most SERIES_HIST_POINTS such points). A cumulative value at a
    multiple of `bin_s` is therefore exact, so rates binned by a multiple of `bin_s` are too.

    `windows`: window lengths whose most bytes (c_j - c_{i-1} over the points i..j within
    the window, as mcnd.eval.linkreport.max_window_bytes computes it off the whole series)
    are tracked exactly as points are made (`peak`).
    """

    def __init__(self, windows: tuple[float, ...] = ()):
        assert all(w <= SERIES_RECENT_S for w in windows)
        self.ring: deque[list[float]] = deque([[0.0, 0]])
        self.hist: list[list[float]] = []
        self.bin_s = SERIES_BIN_S
        self._best = {w: 0 for w in windows}
        self._hist_key: int | None = None

    def __len__(self) -> int:
        return len(self.hist) + len(self.ring)

    def append(self, t: float, total: int) -> None:
        t = round(t, 4)
        ring = self.ring
        if len(ring) >= 2 and t - ring[-2][0] < SERIES_MIN_DT_S:
            ring[-1] = [t, total]  # the last point is not final yet
        else:
            for w in self._best:  # the last point is final: its windows
                self._best[w] = max(self._best[w], self._window_at_last(w))
            ring.append([t, total])
        # keep one point before the span (the c_{i-1} of a window starting in it)
        while len(ring) >= 3 and ring[1][0] < t - SERIES_RECENT_S:
            self._to_hist(ring.popleft())

    def _window_at_last(self, w: float) -> int:
        """Bytes of the window of `w` s ending at the ring's last point."""
        ring = self.ring
        tj, cj = ring[-1]
        k = len(ring) - 1
        while k >= 1 and tj - ring[k - 1][0] <= w:
            k -= 1
        # ring[k] is the first point within the window; before it ring[k - 1], or for the
        # series' first point (0, 0) itself
        if k == 0:
            return cj - ring[0][1] if not self.hist else cj - self.hist[-1][1]
        return cj - ring[k - 1][1]

    def _key(self, t: float) -> int:
        return math.ceil(t / self.bin_s)

    def _to_hist(self, p: list[float]) -> None:
        key = self._key(p[0])
        if self.hist and key == self._hist_key:
            self.hist[-1] = p
        else:
            self.hist.append(p)
            self._hist_key = key
        if len(self.hist) > SERIES_HIST_POINTS:
            self.bin_s *= 5.0 if self.bin_s == SERIES_BIN_S else 2.0
            kept: list[list[float]] = []
            last = None
            for q in self.hist:
                k = self._key(q[0])
                if kept and k == last:
                    kept[-1] = q
                else:
                    kept.append(q)
                last = k
            self.hist = kept
            self._hist_key = last

    def peak(self, w: float) -> int:
        """Most bytes in any window of `w` s, exact over every point made."""
        return max(self._best[w], self._window_at_last(w))

    def points(self) -> list[list[float]]:
        """A copy: the decimated history then the recent points."""
        return [list(p) for p in self.hist] + [list(p) for p in self.ring]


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
    limits: ReassemblyLimits = field(default_factory=ReassemblyLimits)
    max_links: int = DEFAULT_MAX_LINKS

    def __post_init__(self):
        self.t0 = self.clock()
        self._stopping = False
        self._links: dict[int, Link] = {}
        self._lock = threading.Lock()
        self.pool = ReassemblyPool(self.limits.total_bytes)
        self.drops = DropLog(self.local, clock=self.clock)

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
                    limits=self.limits,
                    pool=self.pool,
                    drop_log=self.drops,
                )
                self._links[remote] = link
                if self._stopping:  # after the insert: stopping() sees it or this sees it
                    link.stopping()
            return link

    def stopping(self) -> None:
        """This agent is stopping (Link.stopping on every link, and on any made later).
        Takes no lock: the daemon calls it from its signal handler."""
        self._stopping = True
        for link in list(self._links.values()):
            link.stopping()

    def receive(self, remote: int, channel: str, msg: Message) -> bytes | None:
        """`Link.receive` on remote's link; a new sender beyond `max_links` is dropped."""
        with self._lock:
            known = remote in self._links or len(self._links) < self.max_links
        if not known:
            self.drops.note(None, "too_many_peers", f"agent {remote} on {msg.key}")
            return None
        return self.get(remote).receive(channel, msg)

    def all(self) -> list[Link]:
        with self._lock:
            return [self._links[k] for k in sorted(self._links)]

    def report(self, agent: int | None = None) -> dict:
        """The links.json document (and the drop summaries that are due go to the log)."""
        self.drops.flush()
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
