"""A zenoh session from plain arguments, behind the `Transport` interface.

This package is the only place mcnd imports zenoh. Settings that matter for
metered links (zenoh 1.10.2 as measured here):

- shared memory is on by default and carries large local messages outside
  TCP, where nothing can meter or shape them: mcnd turns it off unless asked;
- multicast scouting is on by default: mcnd turns it off unless asked
  (tests and launches use explicit loopback endpoints);
- `CongestionControl.DROP` (zenoh's default for puts) silently loses
  messages under pressure: every mcnd put uses BLOCK.

A JSON5 file (`--zenoh-config`, `net.zenoh_config`) is loaded first; mode and
multicast scouting from mcnd apply only where the file leaves them unset,
explicit listen/connect endpoints replace the file's, and shared memory and
the lease always follow mcnd's settings. User/password authentication
(`usrpwd_file`, `usrpwd_dictionary`: files of `user:password` lines, only
their owner may read them) sets `transport.auth.usrpwd`: the session
presents the file's credentials and accepts only sessions whose credentials
the dictionary holds (zenoh checks an HMAC of the password on a nonce).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcnd.errors import InputError
from mcnd.net.transport import Message, Request

if TYPE_CHECKING:
    from mcnd.config import NetConfig

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")


def _zenoh():
    import zenoh

    return zenoh


def _priority(channel: str):
    z = _zenoh()
    return {
        "control": z.Priority.INTERACTIVE_HIGH,
        "pose": z.Priority.DATA_HIGH,
        "desc": z.Priority.DATA,
        "loop": z.Priority.DATA,
        "weights": z.Priority.DATA_LOW,
        "stats": z.Priority.BACKGROUND,
    }.get(channel, z.Priority.DATA)


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct TCP ports free on `host` now (the OS picks them; bind soon after)."""
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def read_usrpwd(path: str | Path, dictionary: bool = False) -> list[tuple[str, str]]:
    """The `user:password` lines of a credentials file (one line) or a dictionary.

    Refused (InputError): a file others may read (chmod 600), a line without
    `user:password`, an empty user or password, or a credentials file of more
    than one line."""
    p = Path(path)
    try:
        mode, text = p.stat().st_mode, p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(p, f"cannot read user/password file: {e}") from None
    if mode & 0o077:
        raise InputError(p, f"others may read it (mode {mode & 0o777:o}): chmod 600")
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, pwd = line.strip().partition(":")
        if not sep or not user.strip() or not pwd.strip():
            raise InputError(p, f"line {i}: expected user:password")
        out.append((user.strip(), pwd.strip()))
    if not out or (not dictionary and len(out) != 1):
        raise InputError(p, "expected one user:password line" if not dictionary else "empty")
    return out


def make_zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool = False,
    shared_memory: bool = False,
    lease_s: float | None = None,
    config_file: str | Path | None = None,
    usrpwd_file: str | Path | None = None,
    usrpwd_dictionary: str | Path | None = None,
):
    """A zenoh.Config: the JSON5 file (if any), then these settings (see module doc)."""
    z = _zenoh()
    if mode not in MODES:
        raise InputError("net.mode", f"unknown zenoh mode {mode!r}; choose from {', '.join(MODES)}")
    if config_file:
        p = Path(config_file)
        if not p.is_file():
            raise InputError(p, "zenoh config file not found")
        try:
            cfg = z.Config.from_file(str(p))
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise InputError(p, f"invalid zenoh config: {e}") from None
    else:
        cfg = z.Config()

    def unset(key: str) -> bool:
        return json.loads(cfg.get_json(key)) is None

    auth = {}
    if usrpwd_file:
        ((auth["user"], auth["password"]),) = read_usrpwd(usrpwd_file)
    if usrpwd_dictionary:
        read_usrpwd(usrpwd_dictionary, dictionary=True)  # zenoh reads it when the session opens
        auth["dictionary_file"] = str(Path(usrpwd_dictionary).resolve())
    for ep in list(listen or []) + list(connect or []):
        if "/" not in ep:
            raise InputError(
                "endpoint", f"expected PROTO/ADDRESS:PORT (e.g. tcp/127.0.0.1:7447), got {ep!r}"
            )
    try:
        if unset("mode"):
            cfg.insert_json5("mode", json.dumps(mode))
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if unset("scouting/multicast/enabled"):
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
        if lease_s is not None:
            cfg.insert_json5("transport/link/tx/lease", json.dumps(int(lease_s * 1000)))
        for k, v in auth.items():
            cfg.insert_json5(f"transport/auth/usrpwd/{k}", json.dumps(v))
    except Exception as e:
        raise InputError("zenoh config", str(e)) from None
    return cfg


class _ZRequest(Request):
    def __init__(self, query: Any):
        self._q = query
        self._lock = threading.Lock()
        self.key = str(query.key_expr)
        self.params = {k: v for k, v in dict(query.parameters).items() if not k.startswith("_")}
        p = query.payload
        self.payload = p.to_bytes() if p is not None else None

    def reply(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        with self._lock:
            if self._q is None:
                raise RuntimeError("reply after finish")
            self._q.reply(key, payload, attachment=attachment)

    def finish(self) -> None:
        with self._lock:
            q, self._q = self._q, None
        if q is not None:
            q.drop()  # sends the final: the asker stops waiting


class _Handle:
    def __init__(self, undeclare: Callable[[], None]):
        self._undeclare: Callable[[], None] | None = undeclare

    def close(self) -> None:
        u, self._undeclare = self._undeclare, None
        if u is not None:
            try:
                u()
            except Exception as e:  # session already closed
                log.debug("undeclare: %s", e)


def _guard(fn: Callable, what: str) -> Callable:
    def wrapped(x):
        try:
            fn(x)
        except Exception:
            log.exception("%s callback failed", what)

    return wrapped


class ZenohTransport:
    """The Transport interface on an open zenoh session (see transport.py)."""

    def __init__(self, session: Any):
        self._z = _zenoh()
        self.session = session
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def _publisher(self, key: str, channel: str):
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=self._z.CongestionControl.BLOCK,
                    priority=_priority(channel),
                )
                self._pubs[key] = pub
            return pub

    def put(
        self, key: str, payload: bytes, attachment: bytes | None = None, channel: str = "desc"
    ) -> None:
        self._publisher(key, channel).put(payload, attachment=attachment)

    def subscribe(self, key_expr: str, callback: Callable[[Message], None]):
        def on_sample(s):
            att = s.attachment
            callback(
                Message(str(s.key_expr), s.payload.to_bytes(), att.to_bytes() if att else None)
            )

        sub = self.session.declare_subscriber(key_expr, _guard(on_sample, "subscriber"))
        return _Handle(sub.undeclare)

    def serve(self, key: str, callback: Callable[[Request], None]):
        q = self.session.declare_queryable(
            key, _guard(lambda query: callback(_ZRequest(query)), "queryable")
        )
        return _Handle(q.undeclare)

    def request(
        self,
        key: str,
        params: dict[str, str],
        payload: bytes | None = None,
        attachment: bytes | None = None,
        timeout_s: float = 30.0,
        channel: str = "weights",
    ) -> Iterator[Message]:
        z = self._z
        sel = key + ("?" + ";".join(f"{k}={v}" for k, v in params.items()) if params else "")
        replies = self.session.get(
            sel,
            consolidation=z.ConsolidationMode.NONE,
            timeout=timeout_s,
            congestion_control=z.CongestionControl.BLOCK,
            priority=_priority(channel),
            payload=payload,
            attachment=attachment,
        )
        for r in replies:
            s = r.ok
            if s is None:
                log.debug("query %s: %s", sel, r.err.payload.to_string())
                continue
            att = s.attachment
            yield Message(str(s.key_expr), s.payload.to_bytes(), att.to_bytes() if att else None)

    def declare_token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        return _Handle(tok.undeclare)

    def watch_tokens(self, key_expr: str, callback: Callable[[str, bool], None]):
        put = self._z.SampleKind.PUT

        def on_sample(s):
            callback(str(s.key_expr), s.kind == put)

        sub = self.session.liveliness().declare_subscriber(
            key_expr, _guard(on_sample, "liveliness"), history=True
        )
        return _Handle(sub.undeclare)

    def tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        out = []
        for r in self.session.liveliness().get(key_expr, timeout=timeout_s):
            if r.ok is not None:
                out.append(str(r.ok.key_expr))
        return sorted(set(out))

    def close(self) -> None:
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for p in pubs:
            try:
                p.undeclare()
            except Exception as e:
                log.debug("undeclare publisher: %s", e)
        if not self.session.is_closed():
            try:
                self.session.close()
            except Exception as e:  # a peer that vanished silently: zenoh's close times out
                log.warning("zenoh session close: %s (exiting anyway)", e)


@contextmanager
def open_session(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool = False,
    shared_memory: bool = False,
    lease_s: float | None = None,
    config_file: str | Path | None = None,
    usrpwd_file: str | Path | None = None,
    usrpwd_dictionary: str | Path | None = None,
) -> Iterator[ZenohTransport]:
    """Open a zenoh session as a ZenohTransport; closed on exit."""
    cfg = make_zenoh_config(
        mode, listen, connect, multicast_scouting, shared_memory, lease_s, config_file,
        usrpwd_file, usrpwd_dictionary,
    )  # fmt: skip
    try:
        session = _zenoh().open(cfg)
    except Exception as e:  # a port in use, a bad endpoint
        raise InputError("zenoh", f"cannot open session: {e}") from None
    t = ZenohTransport(session)
    try:
        yield t
    finally:
        t.close()


def session_from_config(net: NetConfig):
    """open_session(...) from a NetConfig section (a context manager)."""
    return open_session(
        mode=net.mode,
        listen=net.listen,
        connect=net.connect,
        multicast_scouting=net.multicast_scouting,
        shared_memory=net.shared_memory,
        lease_s=net.lease_s,
        config_file=net.zenoh_config or None,
        usrpwd_file=net.usrpwd_file or None,
        usrpwd_dictionary=net.usrpwd_dictionary or None,
    )
