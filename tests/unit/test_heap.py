"""trim_heap: freed C-heap memory goes back to the OS (the soak's RSS, issue #11)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from fresh_process import run_fresh

from mcnd.agent.pipeline import rss_mb, trim_heap


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc")
def test_trim_heap_gives_freed_heap_back_while_a_later_block_lives():
    """2000 blocks of 64 kB (under glibc's mmap threshold: from the heap, like the
    tracker's and mapper's per-frame temporaries), all freed but the last: the live block
    at the top of the heap keeps the 125 MB in RSS until trim_heap gives them back."""
    if not trim_heap():
        pytest.skip("no glibc malloc_trim here")  # (the call also emptied the heap's free pages)
    before = rss_mb()
    blocks = [np.ones(8000) for _ in range(2000)]
    last = blocks[-1]
    del blocks
    held = rss_mb()
    assert held - before > 100  # freed, still resident
    assert trim_heap()
    after = rss_mb()
    assert held - after > 100 and after - before < 20, (before, held, after)
    assert last.sum() == 8000


def test_end_mapping_drops_the_mappers_adam_moments(tiny_scene, one_thread):
    """#11 soak: once SLAM is over no frame is mapped, yet the mapper's Adam (two float32
    copies of each submap's parameters) was held through the linger and the final fusion;
    end_mapping lets it go and keeps the field."""
    import torch

    from mcnd.agent.memprobe import held_bytes
    from mcnd.agent.pipeline import Pipeline, make_pose_source
    from mcnd.config import load_config
    from mcnd.data import open_sequence

    seq = open_sequence(tiny_scene / "agent1")
    cheap = ["mapping.iters=2", "mapping.first_iters=3", "mapping.rays=128", "mapping.kf_every=3",
             "field.hash_levels=4", "field.hash_log2_size=12", "field.hash_color_levels=2",
             "field.hash_color_log2_size=10", "field.triplane_channels=4"]  # fmt: skip
    cfg = load_config("cpu", overrides=cheap)
    torch.manual_seed(0)
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    for i in range(4):
        pipe.step(seq.frame(i))
    assert pipe.mapper._opts
    params = sum(p.numel() * p.element_size() for p in pipe.chain.parameters())
    before = held_bytes(pipe)
    x = torch.rand(256, 3) * 0.1
    with torch.no_grad():
        sdf = pipe.chain.query(x).sdf.clone()
    pipe.end_mapping()
    assert not pipe.mapper._opts
    assert before - held_bytes(pipe) >= 1.5 * params  # the moments went
    with torch.no_grad():
        assert torch.equal(pipe.chain.query(x).sdf, sdf)  # the field stays


_ARENAS = """
import ctypes, sys, threading
import numpy as np
from mcnd.agent.malloc import tune_malloc
print(tune_malloc(int(sys.argv[1])))
held, all_in = [], threading.Barrier(4)
def work():
    held.append([np.ones(100) for _ in range(200)])  # small blocks: from the thread's arena
    all_in.wait()  # all alive at once: an exited thread's arena would go to the next one
ts = [threading.Thread(target=work) for _ in range(4)]
[t.start() for t in ts]
[t.join() for t in ts]
ctypes.CDLL(None).malloc_stats()  # per arena, to stderr
"""


@pytest.mark.parametrize("arena_max", [0, 1, "default"])
def test_tune_malloc_bounds_the_threads_arenas(arena_max):
    """mallopt(M_ARENA_MAX) at the start: threads allocating share at most that many arenas
    (glibc gives each new thread its own otherwise, each keeping its freed heap). "default":
    every preset's mapping.malloc_arena_max, 2: the main arena and one more (issue #11 soak)."""
    from mcnd.agent.malloc import tune_malloc
    from mcnd.config import PRESETS, make_config

    if arena_max == "default":
        assert {make_config(k).mapping.malloc_arena_max for k in PRESETS} == {2}
        arena_max = 2

    assert tune_malloc() == {}  # nothing asked: nothing set
    with pytest.raises(ValueError):
        tune_malloc(arena_max=-1)
    p = run_fresh(_ARENAS, str(arena_max))
    assert p.returncode == 0, p.stderr
    arenas = p.stderr.count("Arena ")
    if arenas == 0:
        pytest.skip("no glibc malloc_stats here")
    if arena_max:
        assert p.stdout.strip() == f"{{-8: {arena_max}}}" and arenas == arena_max, p.stderr
    else:
        assert p.stdout.strip() == "{}" and arenas >= 3, p.stderr


def test_trim_heap_frees_mkls_pooled_solve_buffers(one_thread):
    """MKL keeps the work buffers of a dense solve for reuse, sized by the largest one so
    far (the pose graph's 6K x 6K LU grows with the keyframes: the soak's in-use heap
    growth, heaptrack): trim_heap gives them back, and a later solve still works."""
    import torch

    from mcnd.agent.malloc import free_mkl_buffers, mkl_pool_bytes

    g = torch.Generator().manual_seed(0)
    A = torch.randn(600, 600, dtype=torch.float64, generator=g)
    A = A @ A.T + 600 * torch.eye(600, dtype=torch.float64)
    b = torch.randn(600, dtype=torch.float64, generator=g)
    x = torch.linalg.solve(A, b)
    if mkl_pool_bytes() == 0:
        pytest.skip("torch without MKL's memory manager (nothing pooled)")
    assert mkl_pool_bytes() > 500_000  # LU work buffers of a 600 x 600 solve, kept
    assert trim_heap()
    assert mkl_pool_bytes() == 0
    assert free_mkl_buffers() == 0  # nothing left to free
    assert torch.allclose(torch.linalg.solve(A, b), x)
    assert mkl_pool_bytes() > 0  # pooled again by the next solve


def _vm_flags(addr: int) -> list[str]:
    """VmFlags of the mapping holding addr (/proc/self/smaps)."""
    cur = None
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(" ", 1)[0]
            if "-" in head and not line.startswith("VmFlags"):
                try:
                    cur = tuple(int(x, 16) for x in head.split("-"))
                except ValueError:
                    pass
            elif line.startswith("VmFlags") and cur and cur[0] <= addr < cur[1]:
                return line.split()[1:]
    return []


_HUGEPAGES = """
import numpy as np
from test_heap import _vm_flags
from mcnd.agent.malloc import numpy_hugepages
if numpy_hugepages(True) is None:
    print("no switch")
    raise SystemExit
on = np.ones((16 << 20) // 8)
print("on", "hg" in _vm_flags(on.ctypes.data + (8 << 20)), numpy_hugepages(False))
off = np.ones((16 << 20) // 8)
print("off", "hg" in _vm_flags(off.ctypes.data + (8 << 20)), numpy_hugepages(False))
"""


@pytest.mark.skipif(
    not os.path.isdir("/sys/kernel/mm/transparent_hugepage"), reason="no transparent huge pages"
)
def test_numpy_hugepages_off_leaves_big_buffers_unmarked():
    """numpy madvises buffers >= 4 MB for huge pages (the VMA's 'hg' flag); with
    mapping.numpy_hugepages=false a daemon turns that off, so the heap range a freed buffer
    leaves is not khugepaged's to collapse into resident huge pages again. Checked in a
    fresh process, as a daemon sets it at its start: in this one a heap range that an
    earlier test's buffer marked for good can hold the new buffer (after tests/e2e it did)."""
    p = run_fresh(_HUGEPAGES)
    assert p.returncode == 0, p.stderr
    if p.stdout.strip() == "no switch":
        pytest.skip("this numpy has no madvise switch")
    # numpy's default marks it; the switch was on, then off; the next buffer is unmarked
    assert p.stdout.split("\n")[:2] == ["on True True", "off False False"], p.stdout
