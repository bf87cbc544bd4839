"""Zenoh key expressions of mcnd (see protocol/SPEC.md, "Keys").

Every data key is pairwise (``<src>/to/<dst>``) so each byte belongs to one
link and the per-link budget is exact::

    mcnd/<swarm>/<agent>/alive                    liveliness token
    mcnd/<swarm>/<src>/to/<dst>/<channel>         put; channel in control|desc|pose|loop
    mcnd/<swarm>/<agent>/weights                  queryable, ?since=<ver>&for=<peer>
    mcnd/<swarm>/<agent>/stats                    put, low rate (LinkStats)

Agents are decimal integers in [0, 2**31) without leading zeros; a swarm
name is 1-64 characters of ``[A-Za-z0-9_-]`` starting with a letter or
digit (no ``/``, ``*``, ``$``, ``?``, ``#``: nothing zenoh would read as
structure). Builders validate their arguments; :func:`parse_key` turns a
key back into a :class:`ParsedKey` and rejects anything else with
:class:`ProtocolError`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from urllib.parse import parse_qsl

from protocol.errors import ProtocolError

ROOT = "mcnd"
DEFAULT_SWARM = "default"
MAX_AGENT = 2**31 - 1

#: Channels carried on ``<src>/to/<dst>/<channel>`` put keys.
LINK_CHANNELS = ("control", "desc", "pose", "loop")
#: Channels of per-agent keys (no destination).
AGENT_CHANNELS = ("alive", "weights", "stats")

_SWARM_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_AGENT_RE = re.compile(r"0|[1-9][0-9]{0,9}")


@dataclass(frozen=True)
class ParsedKey:
    """A key split into its parts; ``dst`` is None for per-agent keys."""

    swarm: str
    src: int
    dst: int | None
    channel: str


def validate_swarm(name: str) -> str:
    """Return ``name`` if it is a valid swarm name, else raise ProtocolError."""
    if not isinstance(name, str) or not _SWARM_RE.fullmatch(name):
        raise ProtocolError(
            f"invalid swarm name {name!r}: use 1-64 of [A-Za-z0-9_-], starting with a letter or digit",
            "key",
        )
    return name


def validate_agent(agent: int) -> int:
    """Return ``agent`` if it is an agent id in [0, 2**31), else raise ProtocolError."""
    if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent <= MAX_AGENT:
        raise ProtocolError(
            f"invalid agent id {agent!r}: expected an integer in [0, {MAX_AGENT}]", "key"
        )
    return agent


def _agent_part(part: str) -> int:
    if not _AGENT_RE.fullmatch(part) or int(part) > MAX_AGENT:
        raise ProtocolError(f"invalid agent id {part!r} in key", "key")
    return int(part)


def _prefix(swarm: str) -> str:
    return f"{ROOT}/{validate_swarm(swarm)}"


def alive_key(swarm: str, agent: int) -> str:
    """``mcnd/<swarm>/<agent>/alive``: the agent's liveliness token."""
    return f"{_prefix(swarm)}/{validate_agent(agent)}/alive"


def link_key(swarm: str, src: int, dst: int, channel: str) -> str:
    """``mcnd/<swarm>/<src>/to/<dst>/<channel>``: pairwise data (put)."""
    if channel not in LINK_CHANNELS:
        raise ProtocolError(f"invalid link channel {channel!r}: choose from {LINK_CHANNELS}", "key")
    if validate_agent(src) == validate_agent(dst):
        raise ProtocolError(f"link key from agent {src} to itself", "key")
    return f"{_prefix(swarm)}/{src}/to/{dst}/{channel}"


def weights_key(swarm: str, agent: int) -> str:
    """``mcnd/<swarm>/<agent>/weights``: the agent's weights queryable."""
    return f"{_prefix(swarm)}/{validate_agent(agent)}/weights"


def stats_key(swarm: str, agent: int) -> str:
    """``mcnd/<swarm>/<agent>/stats``: the agent's low-rate link report."""
    return f"{_prefix(swarm)}/{validate_agent(agent)}/stats"


def alive_pattern(swarm: str) -> str:
    """Key expression matching every agent's liveliness token in a swarm."""
    return f"{_prefix(swarm)}/*/alive"


def inbox_pattern(swarm: str, dst: int) -> str:
    """Key expression matching every put addressed to ``dst`` (all sources, all channels)."""
    return f"{_prefix(swarm)}/*/to/{validate_agent(dst)}/*"


def stats_pattern(swarm: str) -> str:
    """Key expression matching every agent's stats key in a swarm."""
    return f"{_prefix(swarm)}/*/stats"


def parse_key(key: str) -> ParsedKey:
    """Split a concrete key (no wildcards) into swarm, src, dst, channel.

    Raises ProtocolError for anything that is not one of the keys above.
    """
    if not isinstance(key, str):
        raise ProtocolError(f"key must be a string, got {type(key).__name__}", "key")
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ProtocolError(f"not an mcnd key: {key!r}", "key")
    swarm = validate_swarm(parts[1])
    src = _agent_part(parts[2])
    if len(parts) == 4 and parts[3] in AGENT_CHANNELS:
        return ParsedKey(swarm, src, None, parts[3])
    if len(parts) == 6 and parts[3] == "to" and parts[5] in LINK_CHANNELS:
        dst = _agent_part(parts[4])
        if dst == src:
            raise ProtocolError(f"link key from agent {src} to itself: {key!r}", "key")
        return ParsedKey(swarm, src, dst, parts[5])
    raise ProtocolError(f"malformed mcnd key: {key!r}", "key")


def weights_query(since: int, for_peer: int) -> str:
    """Selector parameters of a weights query: ``since=<ver>&for=<peer>``.

    ``since`` is the version the asking peer holds (0: nothing, answer with
    a full snapshot); ``for_peer`` is the asking agent's id.
    """
    if isinstance(since, bool) or not isinstance(since, int) or since < 0:
        raise ProtocolError(f"invalid weights version {since!r}", "key")
    return f"since={since}&for={validate_agent(for_peer)}"


def parse_weights_query(params: str | Mapping[str, str]) -> tuple[int, int]:
    """``since=<ver>&for=<peer>`` -> (since, peer); ``since`` defaults to 0.

    Accepts the parameter string (with or without a leading ``?``) or a
    mapping of already split parameters; ``for`` is required; unknown or
    repeated parameters raise ProtocolError.
    """
    if isinstance(params, Mapping):
        pairs = list(params.items())
    elif isinstance(params, str):
        text = params[1:] if params.startswith("?") else params
        try:
            pairs = parse_qsl(
                text, keep_blank_values=True, strict_parsing=bool(text), separator="&"
            )
        except ValueError as e:
            raise ProtocolError(f"malformed weights query {params!r}: {e}", "key") from None
    else:
        raise ProtocolError("weights query parameters must be a string or a mapping", "key")
    seen: dict[str, str] = {}
    for k, v in pairs:
        if not isinstance(v, str) or k not in ("since", "for") or k in seen:
            raise ProtocolError(f"unexpected parameter {k!r} in weights query {params!r}", "key")
        seen[k] = v
    if "for" not in seen:
        raise ProtocolError(f"weights query {params!r} lacks for=<peer>", "key")
    since_s = seen.get("since", "0")
    if not re.fullmatch(r"0|[1-9][0-9]{0,18}", since_s):
        raise ProtocolError(f"invalid since={since_s!r} in weights query", "key")
    return int(since_s), _agent_part(seen["for"])
