"""Who is in the swarm: liveliness tokens `mcnd/<swarm>/<agent>/alive`.

Each agent declares its token; a `Peers` watches the others' and turns
token changes into join/leave events on a queue (the zenoh callback only
enqueues). Zenoh withdraws a vanished session's token when its transport
closes (at once for a killed process on the same host, within a lease for a
partition), so a dead peer leaves within a lease.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from typing import Any

from mcnd.net.transport import Transport


def alive_key(swarm: str, agent: int | str) -> str:
    return f"mcnd/{swarm}/{agent}/alive"


def agent_of_alive_key(key: str) -> int | None:
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "mcnd" and parts[3] == "alive" and parts[2].isdigit():
        return int(parts[2])
    return None


@dataclass(frozen=True)
class PeerEvent:
    agent: int
    joined: bool  # False: left


def process_of(hello: Any) -> tuple[str, int, float]:
    """(host, pid, started_unix) of a Hello message or of its dict: which process spoke."""
    get = hello.get if isinstance(hello, dict) else lambda k: getattr(hello, k)
    return (str(get("host")), int(get("pid")), float(get("started_unix")))


def restarted(held: dict | None, hello: Any, since_join: bool) -> bool:
    """Is `hello` from a new process of a peer whose liveliness never showed it leave?

    held: the hello kept from that peer (None: none yet); since_join: a hello already
    came after its latest join (the first hello after a join is the joiner's own, new
    or not). Zenoh shows no leave and no join when a peer's new session declares its
    token while the old session's is still held (killed during a partition, back
    before the lease ran out): then only the hello tells, by another process that
    started no earlier (an older hello replayed is not a restart)."""
    if held is None or not since_join:
        return False
    old, new = process_of(held), process_of(hello)
    return new != old and new[2] >= old[2]


class Peers:
    """Our liveliness token plus the live set of the others; events go to `events`."""

    def __init__(
        self, transport: Transport, swarm: str, agent: int, events: queue.Queue | None = None
    ):
        self.swarm, self.agent = swarm, agent
        self.events: queue.Queue = events if events is not None else queue.Queue()
        self._live: set[int] = set()
        self._lock = threading.Lock()
        self._token = transport.declare_token(alive_key(swarm, agent))
        self._watch = transport.watch_tokens(alive_key(swarm, "*"), self._on_token)

    def _on_token(self, key: str, alive: bool) -> None:
        a = agent_of_alive_key(key)
        if a is None or a == self.agent:
            return
        with self._lock:
            changed = (a not in self._live) if alive else (a in self._live)
            if alive:
                self._live.add(a)
            else:
                self._live.discard(a)
        if changed:
            self.events.put(PeerEvent(a, alive))

    def live(self) -> list[int]:
        with self._lock:
            return sorted(self._live)

    def is_live(self, agent: int) -> bool:
        with self._lock:
            return agent in self._live

    def close(self) -> None:
        self._watch.close()
        self._token.close()
