"""The daemon's inbox: what zenoh callbacks hand to its net thread, bounded in bytes.

Reassembly memory is bounded per link and in total (links.py), but a complete
message then waits in the inbox until the net thread gets to it. A peer that
floods valid-looking messages faster than the net thread decodes them would
grow that queue without limit. Here every queued message holds its payload's
bytes against its sender's share (`peer_bytes`) and the total (`total_bytes`);
a message that does not fit is refused at the door (the caller counts it in
that peer's drops), never silently lost once queued. Peer events, queries and
the stop sentinel are small and always pass.

    inbox = Inbox(peer_bytes=64 << 20, total_bytes=256 << 20)
    if not inbox.put_msg(src, channel, payload):
        drops.note(src, "inbox_full")
    item = inbox.get()   # ("msg", src, channel, payload) | other items as put
"""

from __future__ import annotations

import queue
import threading
from typing import Any

MiB = 1 << 20


class Inbox:
    """A FIFO of work items; ("msg", src, channel, payload) items are bounded in bytes per
    src and in total (thread-safe; one consumer)."""

    def __init__(self, peer_bytes: int = 64 * MiB, total_bytes: int = 256 * MiB):
        if peer_bytes < 1 or total_bytes < 1:
            raise ValueError("inbox limits must be positive")
        self.peer_bytes = int(peer_bytes)
        self.total_bytes = int(total_bytes)
        self._q: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._held: dict[int, int] = {}
        self._total = 0
        self.peak_bytes = 0
        self.refused = 0

    def put_msg(self, src: int, channel: str, payload: bytes) -> bool:
        """Queue a complete message; False (nothing queued) if it would take src's share
        or the total over its limit."""
        n = len(payload)
        with self._lock:
            held = self._held.get(src, 0)
            if held + n > self.peer_bytes or self._total + n > self.total_bytes:
                self.refused += 1
                return False
            self._held[src] = held + n
            self._total += n
            self.peak_bytes = max(self.peak_bytes, self._total)
        self._q.put(("msg", src, channel, payload))
        return True

    def put(self, item: Any) -> None:
        """Queue anything else (peer events, queries, None to stop): never refused."""
        self._q.put(item)

    def get(self, timeout: float | None = None) -> Any:
        """The next item (blocks; queue.Empty after `timeout`); a message's bytes are
        released as it is taken."""
        item = self._q.get(timeout=timeout)
        if isinstance(item, tuple) and len(item) == 4 and item[0] == "msg":
            n = len(item[3])
            with self._lock:
                left = self._held.get(item[1], 0) - n
                if left > 0:
                    self._held[item[1]] = left
                else:
                    self._held.pop(item[1], None)
                self._total = max(0, self._total - n)
        return item

    def held_bytes(self, src: int | None = None) -> int:
        """Bytes of queued messages: of one sender, or of all (src None)."""
        with self._lock:
            return self._total if src is None else self._held.get(src, 0)
