"""What memory a stage keeps: the heap's freed pages go back to the system."""

import numpy as np
import pytest

from nightbake.core import budget


def resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(budget._malloc_trim() is None, reason="not glibc: its allocator keeps its own policy")
def test_freed_heap_pages_go_back_to_the_system():
    # 300 arrays of 96 KiB come from the heap (below malloc's mmap threshold); the last one stays, so
    # that the freed ones lie below the heap's top, where free() alone gives nothing back
    held = [np.ones(96 * 1024 // 8) for _ in range(300)]
    last = held.pop()
    del held
    before = resident_mb()
    budget.release_freed_memory()
    after = resident_mb()
    assert before - after > 20, (before, after)  # about 28 MiB were freed
    assert last.sum() == len(last)
