"""mcnd wire protocol: keys, typed messages, codec, weight deltas.

Depends on numpy, msgpack and zstandard only (no torch, no zenoh). The
full reference is protocol/SPEC.md. Usage::

    from protocol import keys, encode, decode, ProtocolError, CHANNEL_MAX_BYTES
    from protocol.messages import KeyframeDescriptors, Channel
    from protocol.deltas import DeltaEncoder, apply

    # sender (agent 1 -> agent 2)
    key = keys.link_key("default", 1, 2, "desc")        # mcnd/default/1/to/2/desc
    msg = KeyframeDescriptors(kf_ids=ids, frame_indices=idx, timestamps=ts,
                              descriptors=desc_u8, poses=poses_4x4, method=model.name)
    payload = encode(msg, src=1, seq=next_seq)           # bytes, zstd frame
    # (put payload on key with priority msg.CHANNEL.priority)

    # receiver
    parsed = keys.parse_key(sample_key)                  # ParsedKey(swarm, src, dst, channel)
    try:
        env = decode(payload, max_bytes=CHANNEL_MAX_BYTES[parsed.channel],
                     channel=parsed.channel)             # Envelope(src, seq, msg)
    except ProtocolError:
        count_and_drop()

    # weights: one DeltaEncoder per asking peer on the sender
    since, peer = keys.parse_weights_query("since=3&for=2")
    reply = encoders[peer].encode(state_dict_numpy, version=my_version, since=since)
    payload = encode(reply, src=1, seq=n)                # WeightsDelta or WeightsFull
    # the asking peer
    held = apply(held, decode(payload).msg)              # WeightsState(version, tensors)
"""

from protocol import keys
from protocol.codec import CHANNEL_MAX_BYTES, DEFAULT_MAX_BYTES, Envelope, decode, encode
from protocol.errors import ProtocolError
from protocol.messages import SCHEMA_VERSION, Channel

__all__ = [
    "CHANNEL_MAX_BYTES",
    "DEFAULT_MAX_BYTES",
    "SCHEMA_VERSION",
    "Channel",
    "Envelope",
    "ProtocolError",
    "decode",
    "encode",
    "keys",
]
