"""service/memory.py: glibc's arena limit and trim, called for real on this machine."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from ccert.service import memory


def _rss_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_a_trim_after_freeing_many_small_blocks_gives_memory_back() -> None:
    assert memory.limit_arenas(2) is True
    # ~200 MB of small (non-mmapped) blocks, then all freed but the last: the heap's free
    # pages stay resident until malloc_trim returns them
    blocks = [np.ones(2048) for _ in range(12_000)]
    keep = blocks[-1]
    before = _rss_kb()
    del blocks
    memory.release_free_heap()
    after = _rss_kb()
    assert keep.sum() == 2048
    assert after < before - 100_000, (before, after)  # at least 100 MB of the ~200 MB


def test_the_calls_are_no_ops_without_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    memory._libc.cache_clear()
    monkeypatch.setattr(memory.sys, "platform", "darwin")
    try:
        assert memory.limit_arenas() is False and memory.release_free_heap() is False
    finally:
        memory._libc.cache_clear()
