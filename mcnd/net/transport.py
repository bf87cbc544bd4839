"""The transport interface the metered links run on: zenoh (session.py) or in-memory (memory.py).

A transport moves opaque bytes on key expressions: put/subscribe, a
queryable that can answer one request with several replies, and liveliness
tokens. It knows nothing of budgets or channels; `links.py` meters every
byte that goes through it. Callbacks run on the transport's own threads and
must only enqueue.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

# Link channels in priority order (0 = most urgent), as protocol.messages.Channel
# orders them; `stats` is published per agent, not on a link.
CHANNELS: tuple[str, ...] = ("control", "pose", "loop", "desc", "weights")
CHANNEL_PRIORITY: dict[str, int] = {c: i for i, c in enumerate(CHANNELS)}


@dataclass(frozen=True)
class Message:
    """One sample as received: its key, payload and optional attachment."""

    key: str
    payload: bytes
    attachment: bytes | None = None


class Request(abc.ABC):
    """A query received by a queryable; answer with `reply` (any number) then `finish`."""

    key: str
    params: dict[str, str]
    payload: bytes | None

    @abc.abstractmethod
    def reply(self, key: str, payload: bytes, attachment: bytes | None = None) -> None: ...

    @abc.abstractmethod
    def finish(self) -> None:
        """Tell the asker no more replies follow (idempotent)."""


class Closeable(Protocol):
    def close(self) -> None: ...


class Transport(Protocol):
    """What the links, peers and daemon need from a network session."""

    def put(
        self, key: str, payload: bytes, attachment: bytes | None = None, channel: str = "desc"
    ) -> None:
        """Send reliably; blocks while the network is congested (never drops)."""
        ...

    def subscribe(self, key_expr: str, callback: Callable[[Message], None]) -> Closeable: ...

    def serve(self, key: str, callback: Callable[[Request], None]) -> Closeable: ...

    def request(
        self,
        key: str,
        params: dict[str, str],
        payload: bytes | None = None,
        attachment: bytes | None = None,
        timeout_s: float = 30.0,
        channel: str = "weights",
    ) -> Iterator[Message]:
        """Ask every matching queryable; yields the replies until all finish or time out."""
        ...

    def declare_token(self, key: str) -> Closeable: ...

    def watch_tokens(self, key_expr: str, callback: Callable[[str, bool], None]) -> Closeable:
        """callback(key, alive) for every token matching key_expr, present ones included."""
        ...

    def tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the live tokens matching key_expr now."""
        ...

    def close(self) -> None: ...
