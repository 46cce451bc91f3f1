"""What memory a stage keeps: the heap's freed pages go back to the system."""

import numpy as np
import pytest

from nightbake.core import budget


def resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(budget._glibc("malloc_trim") is None, reason="not glibc: its allocator keeps its own policy")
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


FREED_AFTER_LARGE_ARRAYS = """
import numpy as np, sys
from nightbake.core import budget
if sys.argv[1] == "mapped":
    budget.map_large_arrays()
np.ones(16 * 2**20 // 8)  # glibc's own policy: freeing 16 MiB raises its threshold above the arrays below
big, small = [], []
for _ in range(20):  # 2 MiB arrays with a small one after each, which holds the heap's top above them
    big.append(np.ones(2 * 2**20 // 8))
    small.append(np.ones(64 * 1024 // 8))
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
before = rss()
del big  # no trim
print(before - rss())
"""


@pytest.mark.skipif(budget._glibc("mallopt") is None, reason="not glibc: its allocator keeps its own policy")
def test_large_arrays_are_mapped_on_their_own_so_their_pages_leave_when_freed():
    import subprocess
    import sys

    def freed_mb(policy: str) -> float:  # in a process of its own: the policy is the whole process's
        run = subprocess.run([sys.executable, "-c", FREED_AFTER_LARGE_ARRAYS, policy], capture_output=True,
                             text=True, check=True)
        return float(run.stdout)
    assert freed_mb("mapped") > 30 and freed_mb("glibc") < 10  # 40 MiB were freed
