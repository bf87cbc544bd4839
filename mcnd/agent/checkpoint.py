"""Run-folder persistence: atomic writes of field weights, keyframes, poses and versions
(TUM trajectory files: mcnd.eval.trajectory.write_tum).

Every file is written to a temporary sibling and moved into place with
os.replace, so a crash leaves either the old or the new file, never half.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from mcnd.fileio import write_atomic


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
    written atomically: a crash leaves the previous state or this one, never half."""
    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    write_atomic(path, buf.getvalue())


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
