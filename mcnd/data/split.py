"""One sequence -> N contiguous, overlapping agent sequences (Replica layout).

Frames are cut into N equal contiguous segments; each segment is extended
into its neighbours by `overlap` x segment length on each side (clipped at
the ends), so two neighbouring agents share about 2 x overlap x length
frames. Each agent is written as OUT/agent<k> (k from 1) with cam.json and
its GT poses; OUT/split.json records which source frames each agent got.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from mcnd.data.sequence import Sequence
from mcnd.errors import InputError


@dataclass(frozen=True)
class Segment:
    """Agent `name` got frames [start, stop) of the source sequence (after its stride)."""

    name: str
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


def split_ranges(n_frames: int, agents: int, overlap: float = 0.2) -> list[Segment]:
    """The N segments of n_frames frames (see module docstring)."""
    if agents < 1:
        raise InputError("--agents", f"must be >= 1, got {agents}")
    if not 0.0 <= overlap <= 1.0:
        raise InputError("--overlap", f"must be within [0, 1], got {overlap:g}")
    if n_frames < agents:
        raise InputError(
            "--agents", f"{agents} agents need at least {agents} frames, got {n_frames}"
        )
    length = n_frames / agents
    ext = int(math.floor(overlap * length + 0.5))
    out = []
    for k in range(agents):
        start, stop = int(round(k * length)), int(round((k + 1) * length))
        out.append(Segment(f"agent{k + 1}", max(0, start - ext), min(n_frames, stop + ext)))
    return out


def split_sequence(
    seq: Sequence, out_dir: str | Path, agents: int, overlap: float = 0.2
) -> list[Segment]:
    """Write `seq` cut into `agents` overlapping segments under out_dir; returns the segments."""
    from mcnd.data.replica import write_replica_sequence

    segments = split_ranges(len(seq), agents, overlap)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for s in segments:
        write_replica_sequence(seq, out / s.name, range(s.start, s.stop))
    manifest = {
        "source": str(Path(seq.path).resolve()),
        "layout": seq.layout,
        "frames": len(seq),
        "overlap": overlap,
        "agents": [asdict(s) for s in segments],
    }
    (out / "split.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return segments
