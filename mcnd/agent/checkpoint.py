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
