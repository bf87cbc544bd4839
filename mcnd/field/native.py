"""The field's CPU kernels in C (native.c), compiled on first use and loaded with ctypes.

The torch implementations of the hash grid and the tri-plane (hashgrid.py, triplane.py)
form (L, 8, N) index and weight arrays and run a dozen elementwise passes over them; on
the CPU that was about half of a mapping iteration. native.c does the same
arithmetic point by point in one pass. It is plain C (no Python or torch headers), so it
builds in about a second with the system's C compiler (-O3 -march=native); the shared
object is cached under $MCND_CACHE (default ~/.cache/mcnd) by the hash of its source, the
compiler flags and the CPU's feature flags.

Without a C compiler, or with MCND_NATIVE=0, `kernels()` is None and the torch
implementations run (the same values up to float rounding; the tests compare both).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("native.c")
# no -ffast-math and no contraction into FMA: float arithmetic in the torch code's order.
# -fno-trapping-math (no FP exceptions are looked at) lets the compiler vectorise the hash
# grid's corner loops (their compare-and-selects); it changes no value.
_FLAGS = [
    "-O3",
    "-march=native",
    "-std=c99",
    "-fPIC",
    "-shared",
    "-ffp-contract=off",
    "-fno-math-errno",
    "-fno-trapping-math",
]

_P = ctypes.c_void_p
_I = ctypes.c_int64
_SIGNATURES = {
    "mcnd_hash_forward": [_P, _I, _P, _I, _I, _I, _P, _P, _P],
    "mcnd_hash_backward": [_P, _I, _P, _I, _I, _I, _P, _P, _P],
    "mcnd_plane_forward": [_P, _I, _I, _I, _P, _I, _I, _I, _P],
    "mcnd_plane_backward": [_P, _I, _I, _I, _P, _I, _I, _I, _P],
}


def cache_dir() -> Path:
    from mcnd.fileio import cache_root

    return cache_root() / "native"


def _cpu_id() -> str:
    """The CPU's feature flags (-march=native code runs only on such a CPU)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def build(out_dir: Path | None = None, source: Path | None = None) -> Path:
    """Compile native.c, or another plain C file `source` (if not cached), and return the
    shared object's path (named after the source, keyed by its hash).

    Raises RuntimeError when no compiler is found or compilation fails."""
    source = _SOURCE if source is None else Path(source)
    stem = "mcnd_native" if source == _SOURCE else f"mcnd_{source.stem}"
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (cc / gcc) on PATH")
    src = source.read_bytes()
    key = hashlib.sha256(src + " ".join([cc, *_FLAGS, _cpu_id()]).encode()).hexdigest()[:16]
    out_dir = Path(out_dir) if out_dir is not None else cache_dir()
    so = out_dir / f"{stem}_{key}.so"
    if so.exists():
        return so
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)  # concurrent builds: atomic rename
    os.close(fd)
    try:
        try:
            r = subprocess.run(
                [cc, *_FLAGS, str(source), "-o", tmp, "-lm"], capture_output=True, text=True
            )
        except OSError as e:
            raise RuntimeError(f"cannot run the C compiler {cc}: {e}") from e
        if r.returncode != 0:
            raise RuntimeError(f"{cc} failed on {source.name}: {r.stderr.strip()[:500]}")
        os.replace(tmp, so)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return so


def load(source: Path, signatures: dict, what: str) -> ctypes.CDLL | None:
    """The kernels of source built (build) and loaded, their argument types set from
    signatures (name -> ctypes argtypes; they return nothing); None with MCND_NATIVE=0, no
    compiler, or a failed build (logged, naming `what`: the torch implementations run)."""
    if os.environ.get("MCND_NATIVE", "1") == "0":
        return None
    try:
        lib = ctypes.CDLL(str(build(source=source)))
    except (OSError, RuntimeError) as e:
        log.warning("native %s kernels unavailable (%s); using the torch implementations", what, e)
        return None
    for name, args in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None
    return lib


@functools.lru_cache(maxsize=1)
def kernels() -> ctypes.CDLL | None:
    """The loaded field kernels, or None (see load): looked up once."""
    return load(_SOURCE, _SIGNATURES, "field")


def usable(*tensors: torch.Tensor) -> ctypes.CDLL | None:
    """The kernels when every tensor is a CPU float32 tensor, else None."""
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
        return None
    return kernels()


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def hash_forward(
    lib: ctypes.CDLL, x: torch.Tensor, table: torch.Tensor, res: torch.Tensor, dense: torch.Tensor
) -> torch.Tensor:
    """x (N, 3) float32 in [-1, 1]; table (L, T, F) float32; res (L,) int64; dense (L,) bool
    (dense levels first). Returns (N, L * F), as hashgrid.hash_encode's forward."""
    L, T, F = table.shape
    x, table = x.contiguous(), table.detach().contiguous()
    res, dense = res.contiguous(), dense.to(torch.uint8).contiguous()
    out = torch.empty(x.shape[0], L * F, dtype=torch.float32)
    lib.mcnd_hash_forward(
        _ptr(x), x.shape[0], _ptr(table), L, T, F, _ptr(res), _ptr(dense), _ptr(out)
    )
    return out


def hash_backward(
    lib: ctypes.CDLL,
    x: torch.Tensor,
    grad_out: torch.Tensor,
    shape: tuple[int, int, int],
    res: torch.Tensor,
    dense: torch.Tensor,
) -> torch.Tensor:
    """Table gradient (L, T, F) of hash_forward for grad_out (N, L * F)."""
    L, T, F = shape
    x, g = x.contiguous(), grad_out.to(torch.float32).contiguous()
    res, dense = res.contiguous(), dense.to(torch.uint8).contiguous()
    grad = torch.zeros(L, T, F, dtype=torch.float32)
    lib.mcnd_hash_backward(
        _ptr(x), x.shape[0], _ptr(g), L, T, F, _ptr(res), _ptr(dense), _ptr(grad)
    )
    return grad


def triplane_forward(
    lib: ctypes.CDLL, x: torch.Tensor, planes: list[torch.Tensor], axes
) -> torch.Tensor:
    """Sum over planes of the bilinear samples (align_corners, border), as
    triplane._TriPlaneSample's forward: x (N, 3) float32; planes (1, C, H, W) float32,
    plane k spanning axes[k] = (a, b). Returns (N, C)."""
    x = x.contiguous()
    C = planes[0].shape[1]
    out = torch.zeros(x.shape[0], C, dtype=torch.float32)
    for plane, (a, b) in zip(planes, axes, strict=True):
        p = plane.detach().contiguous()
        H, W = p.shape[2], p.shape[3]
        lib.mcnd_plane_forward(_ptr(x), x.shape[0], a, b, _ptr(p), C, H, W, _ptr(out))
    return out


def plane_backward(
    lib: ctypes.CDLL, x: torch.Tensor, a: int, b: int, g: torch.Tensor, height: int, width: int
) -> torch.Tensor:
    """Gradient (C, H * W) of the bilinear samples (align_corners, border) of an (H, W)
    plane at the points (x[:, a], x[:, b]), x (N, 3) float32, for g (N, C)."""
    x, g = x.contiguous(), g.to(torch.float32).contiguous()
    C = g.shape[1]
    grad = torch.zeros(C, height * width, dtype=torch.float32)
    lib.mcnd_plane_backward(_ptr(x), x.shape[0], a, b, _ptr(g), C, height, width, _ptr(grad))
    return grad
