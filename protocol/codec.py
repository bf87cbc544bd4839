"""Encode and decode wire frames (see protocol/SPEC.md, "Frames").

A frame is one zstd frame (level 3, content size and checksum written) of
one msgpack map::

    {"v": 2, "t": <type>, "src": <agent>, "seq": <n>, "body": {<field>: <value>, ...}}

Arrays travel as ``{"dtype": "float32", "shape": [..], "bytes": <little
endian C-order data>}``. Body fields appear in dataclass order and nothing
else varies, so encoding is deterministic (the golden vectors in
tests/unit/golden/ pin it).

:func:`decode` trusts nothing: it checks the compressed size and the
frame's declared content size against ``max_bytes`` before decompressing
(a zip bomb cannot allocate), then the schema version, the type, the exact
field set, every scalar's type and range, every array's dtype (whitelist
and per field), shape (rank, symbolic dimensions, limits, byte length)
before touching its bytes, finiteness of floats, and the message's own
``validate()``. Anything wrong raises :class:`ProtocolError` and nothing
else.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zstandard

from protocol.errors import ProtocolError
from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    ArraySpec,
    Channel,
    Message,
    Record,
    WeightsFull,
)

ZSTD_LEVEL = 3
MiB = 1 << 20
#: Default decode limit, compressed and decompressed.
DEFAULT_MAX_BYTES = 256 * MiB
#: A sensible decode limit per channel (a receiver knows the channel from the key).
CHANNEL_MAX_BYTES: dict[Channel, int] = {
    Channel.CONTROL: 1 * MiB,
    Channel.POSE: 8 * MiB,
    Channel.LOOP: 8 * MiB,
    Channel.DESC: 8 * MiB,
    Channel.WEIGHTS: DEFAULT_MAX_BYTES,
    Channel.STATS: 1 * MiB,
}
#: Array dtypes that may appear on the wire at all.
DTYPES = (
    "uint8", "int8", "int16", "uint32", "int32", "int64", "float16", "float32", "float64",
)  # fmt: skip
MAX_STR = 1024
MAX_LIST = 65536
MAX_DIM = 1 << 31
_INT64 = (-(1 << 63), (1 << 63) - 1)
_ARRAY_KEYS = ("dtype", "shape", "bytes")
_ENVELOPE_KEYS = ("v", "t", "src", "seq", "body")


@dataclass
class Envelope:
    """A decoded frame: who sent it, its sequence number, the message."""

    src: int
    seq: int
    msg: Message
    version: int = SCHEMA_VERSION


@functools.cache
def _fields(cls: type) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls))


# ---------------------------------------------------------------- encode


def _pack_array(a: Any, where: str) -> dict:
    if not isinstance(a, np.ndarray):
        raise ProtocolError(f"{where}: expected a numpy array, got {type(a).__name__}")
    if a.dtype.name not in DTYPES:
        raise ProtocolError(f"{where}: dtype {a.dtype} is not allowed on the wire")
    le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "bytes": le.tobytes()}


def _pack(v: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is np.ndarray:
        return _pack_array(v, where)
    if origin is list:
        (inner,) = typing.get_args(typ)
        return [_pack(x, inner, f"{where}[{i}]") for i, x in enumerate(v)]
    if origin is dict:
        return {str(k): _pack_array(x, f"{where}[{k!r}]") for k, x in v.items()}
    if isinstance(typ, type) and issubclass(typ, Record):
        return _pack_record(v, where)
    if typ is bool:
        return bool(v)
    if typ is int:
        return int(v)
    if typ is float:
        return float(v)
    if typ is str:
        return str(v)
    raise ProtocolError(f"{where}: unsupported field type {typ!r}")  # pragma: no cover


def _pack_record(rec: Record, where: str) -> dict:
    return {
        name: _pack(getattr(rec, name), typ, f"{where}.{name}") for name, typ in _fields(type(rec))
    }


def encode(msg: Message, src: int, seq: int, *, validate: bool = True) -> bytes:
    """One message -> one wire frame (bytes).

    src: the sending agent's id; seq: the sender's sequence number (per link
    and channel is the usual choice). With ``validate`` (default) the frame
    is checked exactly as :func:`decode` would check it, so a sender bug
    raises ProtocolError here instead of at every receiver.
    """
    if not isinstance(msg, Message) or type(msg).TYPE not in MESSAGE_TYPES:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    for name, value in (("src", src), ("seq", seq)):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | np.integer)
            or not 0 <= value <= _INT64[1]
        ):
            raise ProtocolError(f"{name} must be a non-negative int64, got {value!r}")
    obj = {
        "v": SCHEMA_VERSION,
        "t": type(msg).TYPE,
        "src": int(src),
        "seq": int(seq),
        "body": _pack_record(msg, type(msg).TYPE),
    }
    try:
        raw = msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"cannot pack {type(msg).TYPE}: {e}") from None
    if validate:
        _parse_envelope(obj)
    return zstandard.ZstdCompressor(
        level=ZSTD_LEVEL, write_checksum=True, write_content_size=True
    ).compress(raw)


# ---------------------------------------------------------------- decode


def _reject_ext(code: int, data: bytes) -> Any:
    raise ProtocolError("msgpack extension types are not allowed", "msgpack")


def _frame_length(data: bytes, has_checksum: bool) -> int:
    """Compressed length of the zstd frame at the start of data, from its block headers."""
    try:
        pos = zstandard.frame_header_size(data)
    except Exception as e:
        raise ProtocolError(f"bad zstd frame header: {e}", "zstd") from None
    while True:
        if pos + 3 > len(data):
            raise ProtocolError("truncated zstd frame", "zstd")
        header = int.from_bytes(data[pos : pos + 3], "little")
        last, kind, size = header & 1, (header >> 1) & 3, header >> 3
        if kind == 3:
            raise ProtocolError("reserved zstd block type", "zstd")
        pos += 3 + (1 if kind == 1 else size)
        if last:
            break
    return pos + (4 if has_checksum else 0)


def unpack_frame(data: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES) -> dict:
    """Decompress and unpack a frame to its raw msgpack map, with size limits; no schema checks."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"frame must be bytes, got {type(data).__name__}", "size")
    if memoryview(data).nbytes > max_bytes:
        raise ProtocolError(
            f"frame of {memoryview(data).nbytes} bytes exceeds the limit of {max_bytes}", "size"
        )
    data = bytes(data)
    try:
        params = zstandard.get_frame_parameters(data)
    except Exception as e:  # zstandard.ZstdError, or anything odd about the header
        raise ProtocolError(f"not a zstd frame: {e}", "zstd") from None
    size = params.content_size
    if size == zstandard.CONTENTSIZE_UNKNOWN or size == zstandard.CONTENTSIZE_ERROR:
        raise ProtocolError("zstd frame does not declare its content size", "zstd")
    if size > max_bytes:
        raise ProtocolError(
            f"frame content of {size} bytes exceeds the limit of {max_bytes}", "size"
        )
    if _frame_length(data, params.has_checksum) != len(data):
        raise ProtocolError("zstd frame is truncated or followed by other data", "zstd")
    try:
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=max_bytes)
    except Exception as e:
        raise ProtocolError(f"zstd decompression failed: {e}", "zstd") from None
    if len(raw) != size:
        raise ProtocolError("zstd frame content size does not match its data", "zstd")
    try:
        obj = msgpack.unpackb(
            raw, raw=False, strict_map_key=True, use_list=True, ext_hook=_reject_ext
        )
    except ProtocolError:
        raise
    except Exception as e:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ...
        raise ProtocolError(f"bad msgpack: {type(e).__name__}: {e}", "msgpack") from None
    return obj


def decode(
    data: bytes | bytearray | memoryview,
    max_bytes: int = DEFAULT_MAX_BYTES,
    channel: Channel | str | None = None,
) -> Envelope:
    """One wire frame -> Envelope(src, seq, msg), or ProtocolError.

    max_bytes bounds both the frame and its decompressed content (use
    :data:`CHANNEL_MAX_BYTES`); ``channel``, if given, is the channel the
    frame arrived on (from its key) and the message must belong to it.
    """
    obj = unpack_frame(data, max_bytes)
    try:
        env = _parse_envelope(obj)
    except ProtocolError:
        raise
    except Exception as e:  # a bug in a validate() must not escape as anything else
        raise ProtocolError(f"invalid message: {type(e).__name__}: {e}", "semantic") from None
    if channel is not None and channel not in set(Channel):
        raise ProtocolError(f"unknown channel {channel!r}", "channel")
    if channel is not None and type(env.msg).CHANNEL != Channel(channel):
        raise ProtocolError(
            f"{type(env.msg).TYPE} belongs to channel {type(env.msg).CHANNEL}, arrived on {channel}",
            "channel",
        )
    return env


def _int(v: Any, where: str, lo: int = _INT64[0], hi: int = _INT64[1]) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ProtocolError(
            f"{where}: expected an integer in [{lo}, {hi}], got {v!r:.40}", "schema"
        )
    return v


def _parse_envelope(obj: Any) -> Envelope:
    if not isinstance(obj, dict) or tuple(obj) != _ENVELOPE_KEYS:
        raise ProtocolError(f"frame must be a map with keys {_ENVELOPE_KEYS}", "schema")
    if _int(obj["v"], "v") != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {obj['v']} is not {SCHEMA_VERSION}", "version")
    t = obj["t"]
    if not isinstance(t, str) or t not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {t!r:.40}", "type")
    src = _int(obj["src"], "src", 0)
    seq = _int(obj["seq"], "seq", 0)
    cls = MESSAGE_TYPES[t]
    msg = _parse_record(cls, obj["body"], t)
    assert isinstance(msg, Message)
    return Envelope(src=src, seq=seq, msg=msg)


def _parse_record(cls: type[Record], body: Any, where: str) -> Record:
    names = [n for n, _ in _fields(cls)]
    if not isinstance(body, dict) or list(body) != names:
        got = list(body) if isinstance(body, dict) else type(body).__name__
        raise ProtocolError(f"{where}: expected fields {names}, got {got!s:.200}", "schema")
    dims: dict[str, int] = {}
    values = {}
    for name, typ in _fields(cls):
        w = f"{where}.{name}"
        v = body[name]
        if typ is np.ndarray:
            values[name] = _parse_array(v, cls.ARRAYS[name], cls.DIMS, dims, w)
        else:
            values[name] = _parse_value(v, typ, w)
    rec = cls(**values)
    try:
        rec.validate()
    except ProtocolError as e:
        if e.reason == "invalid":
            e.reason = "semantic"
        raise
    return rec


def _parse_value(v: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if origin is list:
        (inner,) = typing.get_args(typ)
        if not isinstance(v, list) or len(v) > MAX_LIST:
            raise ProtocolError(f"{where}: expected a list of at most {MAX_LIST}", "schema")
        return [_parse_value(x, inner, f"{where}[{i}]") for i, x in enumerate(v)]
    if origin is dict:  # dict[str, np.ndarray]: only WeightsFull.tensors
        if not isinstance(v, dict) or len(v) > MAX_LIST:
            raise ProtocolError(f"{where}: expected a map of at most {MAX_LIST} tensors", "schema")
        out = {}
        for k, a in v.items():
            if not isinstance(k, str) or not 0 < len(k) <= MAX_STR:
                raise ProtocolError(f"{where}: bad tensor name {k!r:.40}", "schema")
            out[k] = _parse_array(a, WeightsFull.TENSOR, {}, {}, f"{where}[{k!r}]")
        return out
    if isinstance(typ, type) and issubclass(typ, Record):
        return _parse_record(typ, v, where)
    if typ is bool:
        if not isinstance(v, bool):
            raise ProtocolError(f"{where}: expected a bool", "schema")
        return v
    if typ is int:
        return _int(v, where)
    if typ is float:
        if isinstance(v, bool) or not isinstance(v, float | int) or not math.isfinite(v):
            raise ProtocolError(f"{where}: expected a finite number, got {v!r:.40}", "schema")
        return float(v)
    if typ is str:
        if not isinstance(v, str) or len(v) > MAX_STR:
            raise ProtocolError(
                f"{where}: expected a string of at most {MAX_STR} characters", "schema"
            )
        return v
    raise ProtocolError(f"{where}: unsupported field type")  # pragma: no cover


def _parse_array(
    v: Any, spec: ArraySpec, limits: dict[str, int], dims: dict[str, int], where: str
) -> np.ndarray:
    if not isinstance(v, dict) or tuple(v) != _ARRAY_KEYS:
        raise ProtocolError(f"{where}: an array must be a map with keys {_ARRAY_KEYS}", "array")
    dtype, shape, buf = v["dtype"], v["shape"], v["bytes"]
    if not isinstance(dtype, str) or dtype not in DTYPES or dtype not in spec.dtypes:
        raise ProtocolError(f"{where}: dtype {dtype!r:.40} not in {spec.dtypes}", "array")
    if not isinstance(shape, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIM for s in shape
    ):
        raise ProtocolError(f"{where}: bad shape {shape!s:.80}", "array")
    if not isinstance(buf, bytes):
        raise ProtocolError(f"{where}: array data must be bytes", "array")
    dt = np.dtype(dtype).newbyteorder("<")
    if math.prod(shape) * dt.itemsize != len(buf):
        raise ProtocolError(
            f"{where}: shape {shape} {dtype} does not match {len(buf)} bytes", "array"
        )
    _bind_shape(shape, spec, limits, dims, where)
    a = np.frombuffer(buf, dtype=dt).reshape(shape).astype(np.dtype(dtype), copy=True)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ProtocolError(f"{where}: non-finite values", "nonfinite")
    return a


def _bind_shape(
    shape: list[int], spec: ArraySpec, limits: dict[str, int], dims: dict[str, int], where: str
) -> None:
    """Match shape against the spec's alternatives, binding symbolic dimensions."""
    for alt in spec.shapes:
        if len(alt) != len(shape):
            continue
        bound = dict(dims)
        ok = True
        for want, got in zip(alt, shape, strict=True):
            if isinstance(want, int):
                ok = want == got
            elif want != "*":
                ok = bound.setdefault(want, got) == got and got <= limits.get(want, MAX_DIM)
            if not ok:
                break
        if ok:
            dims.update(bound)
            return
    raise ProtocolError(f"{where}: shape {shape} does not fit {spec.shapes} with {dims}", "array")


__all__ = [
    "CHANNEL_MAX_BYTES",
    "DEFAULT_MAX_BYTES",
    "Envelope",
    "ProtocolError",
    "decode",
    "encode",
    "unpack_frame",
]
