"""trim_heap: freed C-heap memory goes back to the OS (the soak's RSS, issue #11)."""

from __future__ import annotations

import os

import numpy as np
import pytest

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
