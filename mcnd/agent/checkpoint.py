"""Run-folder persistence: atomic writes of field weights, keyframes, poses and versions
(TUM trajectory files: mcnd.eval.trajectory.write_tum).

Every file is written to a temporary sibling and moved into place with
os.replace, so a crash leaves either the old or the new file, never half.
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from pathlib import Path

import numpy as np

from mcnd.fileio import write_atomic, write_atomic_with


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    write_atomic(path, npz_bytes(arrays))


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def save_json_atomic(path: str | Path, obj) -> None:
    write_atomic(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def save_checkpoint(
    ckpt_dir: str | Path,
    field_state: dict[str, np.ndarray],
    keyframes: dict[str, np.ndarray],
    versions: dict,
) -> None:
    """checkpoint/: field.npz (named float32 arrays), keyframes.npz (ids, submaps, poses,
    pixels), versions.json. Each file is atomic; versions.json is written last."""
    d = Path(ckpt_dir)
    save_npz_atomic(d / "field.npz", field_state)
    save_npz_atomic(d / "keyframes.npz", keyframes)
    save_json_atomic(d / "versions.json", versions)


def load_checkpoint(ckpt_dir: str | Path):
    """-> (field_state, keyframes, versions) as saved by save_checkpoint."""
    d = Path(ckpt_dir)
    versions = json.loads((d / "versions.json").read_text())
    return load_npz(d / "field.npz"), load_npz(d / "keyframes.npz"), versions


def save_state_atomic(path: str | Path, state: dict) -> None:
    """torch.save of a resume state (nested dicts/dataclasses of tensors and arrays),
    written atomically: a crash leaves the previous state or this one, never half.
    Streamed into the file: no in-memory copy of the whole file (two, with getvalue, made
    a save's peak ~2x the state's size above the state itself)."""
    import torch

    write_atomic_with(path, lambda f: torch.save(state, f))


def load_state(path: str | Path) -> dict:
    """A state written by save_state_atomic; InputError naming the file when it is
    missing or cannot be read (truncated, not a state, from another layout)."""
    import torch

    from mcnd.errors import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no resume state (nothing was checkpointed; run without --resume)")
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many kinds on a truncated or foreign file
        raise InputError(p, f"unreadable resume state ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or "format" not in state:
        raise InputError(p, "not an mcnd resume state")
    return state


RESUME_FORMAT = 1  # layout of resume/state.pt: format, agent, n_frames, next_frame, parts


def load_resume(path: str | Path, agent: int, n_frames: int) -> dict:
    """The resume state at path for this agent (0: `mcnd run`) and a sequence of
    n_frames; InputError naming the file when it is missing, unreadable or another's."""
    from mcnd.errors import InputError

    state = load_state(path)
    got = (state.get("format"), state.get("agent"), state.get("n_frames"))
    if got != (RESUME_FORMAT, agent, n_frames):
        raise InputError(
            path,
            f"is a state of format {got[0]}, agent {got[1]}, {got[2]} frames; this run is"
            f" format {RESUME_FORMAT}, agent {agent}, {n_frames} frames",
        )
    return state


@contextlib.contextmanager
def restoring(path: str | Path):
    """Around restore calls: a state that does not fit the components built from this
    configuration (other shapes, fields, settings) is an InputError naming the file."""
    from mcnd.errors import InputError

    try:
        yield
    except InputError as e:
        raise InputError(path, f"does not fit this configuration ({e})") from None
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as e:
        raise InputError(
            path, f"does not fit this configuration ({type(e).__name__}: {e})"
        ) from None


class ResumeWriter:
    """Writes resume states (save_state_atomic) to `path` at most every `every_s`
    seconds (0: never), each between two steps: `next_frame` is the first frame not
    done. The state grows with the run (the tracker's keyframes: ~0.7 MB each at
    320x240), so after a save that took t seconds the next waits at least
    t / `max_share` (0: no such bound): saving costs at most that share of the run.
    A crash loses the frames since the last state written, i.e. at most
    `interval_s()` of SLAM."""

    def __init__(
        self, path: str | Path, every_s: float, agent: int, n_frames: int, max_share: float = 0.0
    ):
        self.path, self.every_s = Path(path), float(every_s)
        self.max_share = float(max_share)
        self.agent, self.n_frames = agent, n_frames
        self._last_t = time.monotonic()
        self.last_cost_s = 0.0  # how long the last save took
        self.saved_at = -1  # next_frame of the last state written

    def interval_s(self) -> float:
        """The wait after the last save before the next is due (s)."""
        if self.max_share <= 0:
            return self.every_s
        return max(self.every_s, self.last_cost_s / self.max_share)

    def due(self, next_frame: int, force: bool = False) -> bool:
        if self.every_s <= 0 or next_frame == self.saved_at:
            return False
        return force or time.monotonic() - self._last_t >= self.interval_s()

    def save(self, next_frame: int, **parts) -> float:
        """Write the state now; the seconds it took."""
        t0 = time.monotonic()
        state = {
            "format": RESUME_FORMAT,
            "agent": self.agent,
            "n_frames": self.n_frames,
            "next_frame": int(next_frame),
            **parts,
        }
        save_state_atomic(self.path, state)
        self._last_t, self.saved_at = time.monotonic(), int(next_frame)
        self.last_cost_s = self._last_t - t0
        return self.last_cost_s
