"""``release_memory``: glibc's ``malloc_trim`` gives freed heap pages back (the viewer's resident size
otherwise ratchets up with each thread's arena; see benchmarks/bench_soak.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from refu_viewer.memory import _libc, release_memory


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def test_freed_blocks_go_back_to_the_system():
    assert isinstance(release_memory(), bool)
    if _libc() is None:
        return  # not glibc: nothing to trim
    # Many mid-sized blocks (below the mmap threshold, so they live in the heap), all but the last freed:
    # the hole below the last one stays resident until trimmed.
    blocks = [np.ones(8_000, np.float64) for _ in range(5_000)]  # 5000 x 64 KB = 320 MB
    del blocks[:-1]
    before = _rss_mb()
    release_memory()
    assert _rss_mb() < before - 150, (before, _rss_mb())
