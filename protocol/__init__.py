"""mcnd wire protocol: keys, typed messages, codec, weight deltas.

Depends on numpy, msgpack and zstandard only (no torch, no zenoh).
"""
