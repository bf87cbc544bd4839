"""The one exception type of the wire protocol."""

from __future__ import annotations


class ProtocolError(ValueError):
    """A key, message or weight delta that does not follow protocol/SPEC.md.

    Every failure to parse, decode, validate or apply something that came
    off the wire raises this (never a msgpack, zstd or numpy error), so a
    receiver can count and drop bad input with one ``except ProtocolError``.
    """
