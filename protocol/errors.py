"""The one exception type of the wire protocol."""

from __future__ import annotations

#: Why a frame was rejected, coarse and stable (receivers count drops by it;
#: see protocol/SPEC.md, "Dropped messages").
REASONS = (
    "size",  # frame or declared content larger than the limit
    "zstd",  # not a zstd frame, no content size, truncated, trailing data, bad checksum
    "msgpack",  # not msgpack, extension types, non-string map keys, bad UTF-8
    "version",  # schema version is not ours
    "type",  # unknown message type
    "schema",  # envelope or body fields, scalar types and ranges, string/list lengths
    "array",  # array dtype, shape, symbolic dimension limits, byte length
    "nonfinite",  # NaN or inf in a float array
    "semantic",  # the message's own validate(): non-rigid poses, inconsistent sizes
    "channel",  # the type does not belong to the channel it arrived on
    "src_mismatch",  # the frame's src is not the agent its key names
    "replay",  # a sequence number already seen (or too old) on this link and channel
    "apply",  # a weight delta that does not apply to what is held
    "key",  # a key that is not an mcnd key, or query parameters that do not parse
    "invalid",  # anything else
)


class ProtocolError(ValueError):
    """A key, message or weight delta that does not follow protocol/SPEC.md.

    Every failure to parse, decode, validate or apply something that came
    off the wire raises this (never a msgpack, zstd or numpy error), so a
    receiver can count and drop bad input with one ``except ProtocolError``.
    ``reason`` is one of :data:`REASONS`, for counting drops by kind.
    """

    def __init__(self, message: str, reason: str = "invalid"):
        super().__init__(message)
        self.reason = reason if reason in REASONS else "invalid"
