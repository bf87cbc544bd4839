"""glibc malloc settings for a daemon (issue #11 soak): mallopt at the process's start.

Set from the run's config (mapping.malloc_*) by `run_agent` before its threads exist:
what MALLOC_ARENA_MAX / GLIBC_TUNABLES would do, but from the config, so `mcnd start`
and `mcnd launch` need no environment. A light module (ctypes only): a test's child
process imports it without torch.
"""

from __future__ import annotations

import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8  # glibc's malloc.h


def tune_malloc(arena_max: int = 0, mmap_threshold_kb: int = 0, trim_threshold_kb: int = 0) -> dict:
    """glibc's mallopt at a process's start (what MALLOC_ARENA_MAX / GLIBC_TUNABLES do
    before it starts): at most arena_max arenas (one each thread otherwise, up to 8 x cores,
    each keeping its own freed heap), blocks of mmap_threshold_kb and more mmapped (given
    back at free; fixing it stops glibc raising it to the largest block freed, up to 32 MB),
    trim_threshold_kb of free heap top kept. 0: glibc's default, not set. Returns what was
    set ({} where there is no glibc or nothing asked); ValueError on a negative value."""
    import ctypes

    want = {M_ARENA_MAX: arena_max, M_MMAP_THRESHOLD: mmap_threshold_kb * 1024,
            M_TRIM_THRESHOLD: trim_threshold_kb * 1024}  # fmt: skip
    if any(v < 0 for v in want.values()):
        raise ValueError(f"malloc settings must be >= 0, got {want}")
    want = {k: v for k, v in want.items() if v > 0}
    if not want:
        return {}
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return {}
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return {k: v for k, v in want.items() if mallopt(k, v) == 1}


def numpy_hugepages(on: bool) -> bool | None:
    """Whether numpy madvises its buffers of 4 MB and more for transparent huge pages
    (MADV_HUGEPAGE; numpy's default: on, where the kernel has THP). Such a buffer often
    lies inside a glibc heap (the dynamic mmap threshold rises to 32 MB), so the madvise
    marks that part of the heap for huge pages for good: after the buffer is freed and
    malloc_trim gives its pages back, khugepaged (max_ptes_none 511 by default) collapses
    the range into huge pages again, and the freed heap is resident once more. Returns the
    previous setting, or None where this numpy has no such switch."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    return None if setter is None else bool(setter(bool(on)))


def _mkl():
    """The library exporting MKL's service functions (torch's wheels link MKL statically
    into libtorch_cpu.so, loaded RTLD_LOCAL: not in the process's global symbols), or
    None: no MKL (or torch not imported yet, nothing of MKL's to free)."""
    import os
    import sys

    torch = sys.modules.get("torch")
    if torch is None:
        return None  # looked up again later: torch may be imported by then
    return _mkl_in(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))


@functools.cache
def _mkl_in(torch_lib: str):
    """The first of the process's own symbols and torch_lib that exports MKL's service
    functions (looked up once a path), or None."""
    import ctypes

    for name in (None, torch_lib):
        try:
            lib = ctypes.CDLL(name)
            _ = lib.mkl_serv_free_buffers, lib.mkl_serv_mem_stat  # AttributeError: none
        except (OSError, AttributeError):
            continue
        lib.mkl_serv_mem_stat.restype = ctypes.c_int64
        lib.mkl_serv_mem_stat.argtypes = [ctypes.POINTER(ctypes.c_int)]
        lib.mkl_serv_free_buffers.restype = None
        return lib
    return None


def mkl_pool_bytes() -> int:
    """Bytes MKL's memory manager holds (mkl_mem_stat: its buffers in use and pooled for
    reuse); 0 without MKL."""
    import ctypes

    lib = _mkl()
    return int(lib.mkl_serv_mem_stat(ctypes.byref(ctypes.c_int()))) if lib is not None else 0


def free_mkl_buffers() -> int:
    """Give MKL's pooled buffers back (mkl_free_buffers: the unused buffers of every
    thread). MKL keeps each thread's BLAS/LAPACK work buffers for reuse, sized by the
    largest call so far: the pose graph's and the global BA's dense solves grow with the
    keyframes (a 6K x 6K LU), so the pool grows all run (heaptrack, one agent at 160x120,
    frames 300 -> 590: +3.5 MB of the +6.3 MB in use). Returns the bytes freed (0 without
    MKL); the next call allocates its buffers again."""
    lib = _mkl()
    if lib is None:
        return 0
    before = mkl_pool_bytes()
    lib.mkl_serv_free_buffers()
    return max(0, before - mkl_pool_bytes())
