"""Golden wire vectors: the checked-in frames decode to the sample messages and re-encode
byte-identically. Regenerate (only with a schema version bump) with
``.venv/bin/python tests/unit/test_protocol_golden.py --write``."""

import json
import sys
from pathlib import Path

import msgpack
import pytest
import zstandard
from protocol_samples import assert_same, sample_messages

from protocol import SCHEMA_VERSION, decode, encode

GOLDEN = Path(__file__).parent / "golden" / f"protocol_v{SCHEMA_VERSION}.json"
SRC, SEQ = 2, 41


def _golden() -> dict[str, str]:
    return json.loads(GOLDEN.read_text())["frames"]


def test_golden_file_covers_every_sample():
    assert set(_golden()) == set(sample_messages())


@pytest.mark.parametrize("name", sorted(sample_messages()))
def test_golden_frame_decodes_and_re_encodes_identically(name):
    frame = bytes.fromhex(_golden()[name])
    env = decode(frame)
    assert (env.src, env.seq) == (SRC, SEQ)
    assert_same(env.msg, sample_messages()[name])
    assert encode(env.msg, env.src, env.seq) == frame
    # the msgpack layer alone is pinned too (independent of the zstd build)
    raw = zstandard.ZstdDecompressor().decompress(frame)
    obj = msgpack.unpackb(raw, raw=False)
    assert list(obj) == ["v", "t", "src", "seq", "body"] and obj["t"] == name


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    frames = {k: encode(m, SRC, SEQ).hex() for k, m in sample_messages().items()}
    doc = {
        "schema_version": SCHEMA_VERSION,
        "note": "mcnd wire frames (zstd level 3, checksum, content size; msgpack use_bin_type); "
        "see protocol/SPEC.md and tests/unit/protocol_samples.py",
        "src": SRC,
        "seq": SEQ,
        "frames": frames,
    }
    GOLDEN.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {GOLDEN}")
