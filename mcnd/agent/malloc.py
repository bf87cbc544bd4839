"""glibc malloc settings for a daemon (issue #11 soak): mallopt at the process's start.

Set from the run's config (mapping.malloc_*) by `run_agent` before its threads exist:
what MALLOC_ARENA_MAX / GLIBC_TUNABLES would do, but from the config, so `mcnd start`
and `mcnd launch` need no environment. A light module (ctypes only): a test's child
process imports it without torch.
"""

from __future__ import annotations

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
