"""An in-memory transport with the zenoh transport's interface, for unit tests.

Transports created on one `MemoryBus` see each other: puts reach matching
subscribers, requests reach matching queryables, liveliness tokens appear and
vanish (closing a transport drops its tokens, as a killed peer's do).
Delivery is synchronous and in order; callbacks still must only enqueue.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Callable, Iterator

from mcnd.net.transport import Message, Request


def key_matches(expr: str, key: str) -> bool:
    """Does the concrete `key` match the key expression `expr` (`*` one chunk, `**` any)?"""

    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        if not k:
            return False
        return (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


class MemoryBus:
    """The shared medium of a set of MemoryTransports."""

    def __init__(self):
        self.lock = threading.RLock()
        self.subs: dict[int, tuple[str, Callable[[Message], None]]] = {}
        self.queryables: dict[int, tuple[str, Callable[[Request], None]]] = {}
        self.tokens: dict[int, str] = {}
        self.watchers: dict[int, tuple[str, Callable[[str, bool], None]]] = {}
        self.ids = itertools.count(1)
        self.owner: dict[int, MemoryTransport] = {}


class _MemRequest(Request):
    def __init__(self, key: str, params: dict[str, str], payload: bytes | None, out: queue.Queue):
        self.key = key
        self.params = dict(params)
        self.payload = payload
        self._out = out
        self._done = False
        self._lock = threading.Lock()

    def reply(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        with self._lock:
            if self._done:
                raise RuntimeError("reply after finish")
            self._out.put(Message(key, bytes(payload), attachment))

    def finish(self) -> None:
        with self._lock:
            if not self._done:
                self._done = True
                self._out.put(None)


class _MemHandle:
    def __init__(self, t: MemoryTransport, table: str, hid: int):
        self._t, self._table, self._id = t, table, hid

    def close(self) -> None:
        self._t._remove(self._table, self._id)


class MemoryTransport:
    """The Transport interface on a MemoryBus (see transport.py)."""

    def __init__(self, bus: MemoryBus, name: str = "mem"):
        self.bus = bus
        self.zid = name
        self._closed = False

    def _add(self, table: str, value) -> _MemHandle:
        with self.bus.lock:
            hid = next(self.bus.ids)
            getattr(self.bus, table)[hid] = value
            self.bus.owner[hid] = self
        return _MemHandle(self, table, hid)

    def _remove(self, table: str, hid: int) -> None:
        with self.bus.lock:
            removed = getattr(self.bus, table).pop(hid, None)
            self.bus.owner.pop(hid, None)
            watchers = list(self.bus.watchers.values()) if table == "tokens" else []
        if removed is not None and table == "tokens":
            for expr, cb in watchers:
                if key_matches(expr, removed):
                    cb(removed, False)

    def put(
        self, key: str, payload: bytes, attachment: bytes | None = None, channel: str = "desc"
    ) -> None:
        if self._closed:
            raise RuntimeError("transport closed")
        with self.bus.lock:
            targets = [
                cb
                for hid, (expr, cb) in self.bus.subs.items()
                if key_matches(expr, key) and self.bus.owner[hid] is not self
            ]
        msg = Message(key, bytes(payload), attachment)
        for cb in targets:
            cb(msg)

    def subscribe(self, key_expr: str, callback: Callable[[Message], None]):
        return self._add("subs", (key_expr, callback))

    def serve(self, key: str, callback: Callable[[Request], None]):
        return self._add("queryables", (key, callback))

    def request(
        self,
        key: str,
        params: dict[str, str],
        payload: bytes | None = None,
        attachment: bytes | None = None,
        timeout_s: float = 30.0,
        channel: str = "weights",
    ) -> Iterator[Message]:
        with self.bus.lock:
            targets = [
                cb
                for hid, (expr, cb) in self.bus.queryables.items()
                if key_matches(expr, key) and self.bus.owner[hid] is not self
            ]
        out: queue.Queue = queue.Queue()
        for cb in targets:
            cb(_MemRequest(key, params, payload, out))
        pending = len(targets)
        deadline = time.monotonic() + timeout_s
        while pending:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                m = out.get(timeout=left)
            except queue.Empty:
                return
            if m is None:
                pending -= 1
            else:
                yield m

    def declare_token(self, key: str):
        h = self._add("tokens", key)
        with self.bus.lock:
            watchers = list(self.bus.watchers.values())
        for expr, cb in watchers:
            if key_matches(expr, key):
                cb(key, True)
        return h

    def watch_tokens(self, key_expr: str, callback: Callable[[str, bool], None]):
        with self.bus.lock:
            present = [k for k in self.bus.tokens.values() if key_matches(key_expr, k)]
            h = self._add("watchers", (key_expr, callback))
        for k in present:
            callback(k, True)
        return h

    def tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        with self.bus.lock:
            return sorted({k for k in self.bus.tokens.values() if key_matches(key_expr, k)})

    def close(self) -> None:
        """Leave the bus: subscriptions, queryables and tokens go (peers see the tokens vanish)."""
        self._closed = True
        with self.bus.lock:
            mine = [
                (table, hid)
                for table in ("subs", "queryables", "watchers", "tokens")
                for hid in list(getattr(self.bus, table))
                if self.bus.owner.get(hid) is self
            ]
        for table, hid in mine:
            self._remove(table, hid)
