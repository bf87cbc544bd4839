"""A fuzzer of mcnd's receive path: malformed traffic for every key a daemon listens to.

`Fuzzer(swarm, target, src, seed)` makes `FuzzCase`s, each a put (key,
payload, chunk attachment) with the drop reason a correct receiver must
count for it (`expect`), or a weights query with absurd parameters. The
kinds cover protocol/SPEC.md's checks one by one: random bytes, truncated
and bombed zstd, wrong versions, types and channels, declared-huge shapes,
NaN/inf arrays, non-rigid poses, replayed and too-old sequence numbers, a
src that is not the key's agent, chunk headers that lie (huge counts,
indices past the count, no header, partial messages that never finish),
and keys that are no mcnd key. Used by tests/integration/test_fuzz.py
(on a running daemon) and bench/fuzz.py (long runs); no zenoh here.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import msgpack
import numpy as np
import zstandard

from mcnd.net.links import CHUNK_HEADER
from protocol import encode, keys
from protocol.messages import SCHEMA_VERSION, Hello, KeyframeDescriptors

#: The kinds of put, each with the reason a receiver drops it for.
PUT_KINDS: dict[str, str] = {
    "random_bytes": "zstd",
    "truncated_zstd": "zstd",
    "zstd_bomb": "size",
    "zstd_no_size": "zstd",
    "random_msgpack": "schema",
    "wrong_version": "version",
    "wrong_type": "type",
    "wrong_channel": "channel",
    "missing_field": "schema",
    "huge_shape": "array",
    "shape_mismatch": "array",
    "bad_dtype": "array",
    "nan_array": "nonfinite",
    "inf_array": "nonfinite",
    "non_rigid_pose": "semantic",
    "src_mismatch": "src_mismatch",
    "replay": "replay",
    "too_old_seq": "replay",
    "huge_chunk_count": "too_large",
    "bad_chunk_index": "bad_chunk_header",
    "no_chunk_header": "no_chunk_header",
    "never_finished": "",  # held, then evicted or expired: counted later
}
#: Weights query parameters a daemon must refuse (each one dropped, reason "key").
BAD_QUERIES: tuple[dict[str, str], ...] = (
    {"since": "-1", "for": "1"},
    {"since": "99999999999999999999999", "for": "1"},
    {"since": "1e9", "for": "1"},
    {"for": "abc"},
    {"for": "2147483648"},
    {"for": "007"},
    {"since": "3"},
    {"since": "0", "for": "1", "extra": "x" * 500},
    {"since": "0", "for": "12345"},  # a well-formed query for an agent that is not live
)
BOMB_BYTES = 64 << 20  # declared content of the zstd bomb (all zeros, ~2 kB compressed)


@dataclass(frozen=True)
class FuzzCase:
    kind: str
    key: str
    payload: bytes
    attachment: bytes | None
    expect: str  # the drop reason a receiver must count ("" = held, counted later)


def _zstd(raw: bytes, with_size: bool = True) -> bytes:
    return zstandard.ZstdCompressor(
        level=3, write_checksum=True, write_content_size=with_size
    ).compress(raw)


def _zstd_stream(raw: bytes) -> bytes:
    """A zstd frame that does not declare its content size (streamed)."""
    c = zstandard.ZstdCompressor(level=3, write_content_size=False).compressobj()
    return c.compress(raw) + c.flush()


def _frame_obj(payload: bytes) -> dict:
    return msgpack.unpackb(zstandard.ZstdDecompressor().decompress(payload), raw=False)


def _pack(obj: dict) -> bytes:
    return _zstd(msgpack.packb(obj, use_bin_type=True))


class Fuzzer:
    """Malformed traffic from agent `src` to agent `target` in `swarm` (seeded, reproducible)."""

    def __init__(self, swarm: str, target: int, src: int, seed: int = 0):
        self.swarm, self.target, self.src = swarm, target, src
        self.rng = np.random.default_rng(seed)
        self.seq = 1 << 20  # valid frames count up from here; replays reuse old numbers
        self.mid = 1 << 30  # chunk message ids of the fuzzer's own framing
        self._bomb = _zstd(bytes(BOMB_BYTES))  # compressed once, ~2 kB
        self.accepted_seq = 0

    # ---- helpers -------------------------------------------------------------------
    def key(self, channel: str) -> str:
        return keys.link_key(self.swarm, self.src, self.target, channel)

    def _one_chunk(self) -> bytes:
        self.mid += 1
        return CHUNK_HEADER.pack(self.mid & 0xFFFFFFFF, 0, 1)

    def _kf_desc(self, n: int = 2) -> KeyframeDescriptors:
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, 3] = self.rng.normal(size=(n, 3))
        return KeyframeDescriptors(
            kf_ids=np.arange(1000, 1000 + n, dtype=np.int64),
            frame_indices=np.arange(n, dtype=np.int64),
            timestamps=np.arange(n, dtype=np.float64),
            descriptors=self.rng.integers(0, 255, size=(n, 64), dtype=np.uint8),
            poses=poses,
            method="fuzz",
        )

    def _valid(self, src: int | None = None, seq: int | None = None) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        return encode(self._kf_desc(), src=self.src if src is None else src, seq=seq)

    # ---- cases ---------------------------------------------------------------------
    def case(self, kind: str) -> FuzzCase:
        """One put of the given kind (see PUT_KINDS)."""
        return getattr(self, f"_{kind}")()

    def cases(self, n: int, kinds: list[str] | None = None) -> Iterator[FuzzCase]:
        """n bad cases, kinds drawn at random; a valid frame goes first and before each
        replay (so there is an accepted sequence number to replay)."""
        kinds = kinds or list(PUT_KINDS)
        yield self.valid_case()
        for _ in range(n):
            kind = kinds[int(self.rng.integers(len(kinds)))]
            if kind == "replay":
                yield self.valid_case()
            yield self.case(kind)

    def valid_case(self) -> FuzzCase:
        """A frame any receiver accepts (src and seq in order): the control for the others."""
        p = self._valid()
        self.accepted_seq = self.seq
        return FuzzCase("valid", self.key("desc"), p, self._one_chunk(), "")

    def _put(self, kind: str, payload: bytes, channel: str = "desc") -> FuzzCase:
        return FuzzCase(kind, self.key(channel), payload, self._one_chunk(), PUT_KINDS[kind])

    def _random_bytes(self) -> FuzzCase:
        n = int(self.rng.integers(0, 4000))
        return self._put("random_bytes", self.rng.bytes(n))

    def _truncated_zstd(self) -> FuzzCase:
        p = self._valid()
        return self._put("truncated_zstd", p[: int(self.rng.integers(1, len(p) - 1))])

    def _zstd_bomb(self) -> FuzzCase:
        return self._put("zstd_bomb", self._bomb)

    def _zstd_no_size(self) -> FuzzCase:
        return self._put("zstd_no_size", _zstd_stream(bytes(10_000)))

    def _random_msgpack(self) -> FuzzCase:
        obj = {"v": SCHEMA_VERSION, "t": "kf_desc", "src": self.src, "seq": 1, "body": [1, 2]}
        return self._put("random_msgpack", _pack(obj))

    def _mutated(self, kind: str, mutate, channel: str = "desc") -> FuzzCase:
        obj = _frame_obj(self._valid())
        mutate(obj)
        return self._put(kind, _pack(obj), channel)

    def _wrong_version(self) -> FuzzCase:
        wrong = [v for v in range(99) if v != SCHEMA_VERSION]
        return self._mutated("wrong_version", lambda o: o.update(v=int(self.rng.choice(wrong))))

    def _wrong_type(self) -> FuzzCase:
        return self._mutated("wrong_type", lambda o: o.update(t="kf_desc_v9"))

    def _wrong_channel(self) -> FuzzCase:
        self.seq += 1
        hello = encode(Hello(agent=self.src, swarm=self.swarm), src=self.src, seq=self.seq)
        return self._put("wrong_channel", hello, "pose")

    def _missing_field(self) -> FuzzCase:
        return self._mutated("missing_field", lambda o: o["body"].pop("poses"))

    def _huge_shape(self) -> FuzzCase:
        def m(o):
            o["body"]["poses"]["shape"] = [1 << 31, 4, 4]

        return self._mutated("huge_shape", m)

    def _shape_mismatch(self) -> FuzzCase:
        def m(o):
            o["body"]["kf_ids"]["shape"] = [3]  # N=3 against 2 rows of the others

        return self._mutated("shape_mismatch", m)

    def _bad_dtype(self) -> FuzzCase:
        def m(o):
            o["body"]["poses"]["dtype"] = "object"

        return self._mutated("bad_dtype", m)

    def _nonfinite(self, kind: str, value: float) -> FuzzCase:
        msg = self._kf_desc()
        msg.poses[0, 0, 3] = value
        self.seq += 1
        return self._put(kind, encode(msg, src=self.src, seq=self.seq, validate=False))

    def _nan_array(self) -> FuzzCase:
        return self._nonfinite("nan_array", np.nan)

    def _inf_array(self) -> FuzzCase:
        return self._nonfinite("inf_array", np.inf)

    def _non_rigid_pose(self) -> FuzzCase:
        msg = self._kf_desc()
        msg.poses[0, :3, :3] *= 1.5  # a scaled rotation
        self.seq += 1
        return self._put("non_rigid_pose", encode(msg, src=self.src, seq=self.seq, validate=False))

    def _src_mismatch(self) -> FuzzCase:
        other = self.src + 1 if self.src + 1 != self.target else self.src + 2
        return self._put("src_mismatch", self._valid(src=other))

    def _replay(self) -> FuzzCase:
        """The frame with the last accepted sequence number again (valid_case first)."""
        return self._put("replay", self._valid(seq=self.accepted_seq))

    def _too_old_seq(self) -> FuzzCase:
        return self._put("too_old_seq", self._valid(seq=max(0, self.accepted_seq - 100_000)))

    def _huge_chunk_count(self) -> FuzzCase:
        self.mid += 1
        att = CHUNK_HEADER.pack(self.mid & 0xFFFFFFFF, 0, 65535)
        return FuzzCase(
            "huge_chunk_count", self.key("desc"), self.rng.bytes(16_000), att, "too_large"
        )

    def _bad_chunk_index(self) -> FuzzCase:
        self.mid += 1
        att = CHUNK_HEADER.pack(self.mid & 0xFFFFFFFF, 7, 7)
        return FuzzCase("bad_chunk_index", self.key("loop"), b"x" * 100, att, "bad_chunk_header")

    def _no_chunk_header(self) -> FuzzCase:
        att = None if self.rng.random() < 0.5 else self.rng.bytes(int(self.rng.integers(1, 20)))
        if att is not None and len(att) == CHUNK_HEADER.size:
            att += b"\0"
        return FuzzCase(
            "no_chunk_header", self.key("control"), self._valid(), att, "no_chunk_header"
        )

    def _never_finished(self) -> FuzzCase:
        self.mid += 1
        att = CHUNK_HEADER.pack(self.mid & 0xFFFFFFFF, 0, 30_000)  # allowed count on desc
        return FuzzCase("never_finished", self.key("desc"), self.rng.bytes(16_000), att, "")

    # ---- keys and queries ----------------------------------------------------------
    def bad_keys(self) -> list[str]:
        """Keys in the target's inbox pattern that are no valid mcnd key (no agent to blame)."""
        base = f"mcnd/{self.swarm}"
        return [f"{base}/x1/to/{self.target}/desc", f"{base}/007/to/{self.target}/pose"]

    def bad_queries(self) -> list[dict[str, str]]:
        return [dict(q) for q in BAD_QUERIES]


def expected_counts(cases: list[FuzzCase]) -> dict[str, int]:
    """The drop counts by reason that a receiver must report for these cases."""
    out: dict[str, int] = {}
    for c in cases:
        if c.expect:
            out[c.expect] = out.get(c.expect, 0) + 1
    return out


__all__ = ["BAD_QUERIES", "PUT_KINDS", "FuzzCase", "Fuzzer", "expected_counts"]
