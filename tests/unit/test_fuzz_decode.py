"""Every malformed frame of the fuzzer is rejected by the decoder with its reason, and the
chunk-framing cases by a link with theirs (the receive path below the daemon)."""

from __future__ import annotations

import math

import pytest

from mcnd.net.links import Link
from mcnd.net.memory import MemoryBus, MemoryTransport
from mcnd.net.transport import Message
from protocol import CHANNEL_MAX_BYTES, ProtocolError, decode, keys
from protocol.errors import REASONS
from tests.fuzzer import PUT_KINDS, Fuzzer

DECODE_KINDS = [
    k for k, r in PUT_KINDS.items() if r in REASONS and r not in ("src_mismatch", "replay")
]
LINK_KINDS = ["huge_chunk_count", "bad_chunk_index", "no_chunk_header"]


@pytest.fixture(scope="module")
def fuzzer():
    return Fuzzer("default", target=1, src=9, seed=3)


@pytest.mark.parametrize("kind", DECODE_KINDS)
def test_decoder_rejects_each_kind_with_its_reason(fuzzer, kind):
    for _ in range(5):  # several draws of the random kinds
        case = fuzzer.case(kind)
        ch = keys.parse_key(case.key).channel
        with pytest.raises(ProtocolError) as e:
            decode(case.payload, max_bytes=CHANNEL_MAX_BYTES[ch], channel=ch)
        assert e.value.reason == case.expect, (kind, str(e.value))


def test_valid_replay_and_src_cases_decode(fuzzer):
    """These are valid frames; the receiver drops them on their src and seq (daemon level)."""
    v = fuzzer.valid_case()
    env = decode(v.payload, channel="desc")
    assert env.src == 9 and env.seq == fuzzer.accepted_seq
    assert decode(fuzzer.case("replay").payload).seq == env.seq
    assert decode(fuzzer.case("src_mismatch").payload).src != 9


@pytest.mark.parametrize("kind", LINK_KINDS)
def test_link_drops_bad_chunk_framing_with_its_reason(fuzzer, kind):
    link = Link(MemoryTransport(MemoryBus()), 1, 9, math.inf, 64_000)
    for _ in range(20):
        c = fuzzer.case(kind)
        assert (
            link.receive(keys.parse_key(c.key).channel, Message(c.key, c.payload, c.attachment))
            is None
        )
    t = link.totals()
    assert t.drops == {PUT_KINDS[kind]: 20} and t.partial_bytes == 0
    link.shutdown()
