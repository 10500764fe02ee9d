"""difftex.memory: the free heap pages go back to the system between stages (issue 15's
memory target at 5 MP)."""

import platform
import subprocess
import sys

import pytest

#: 3000 blocks of 64 KB (below glibc's mmap threshold, so they live in the heap) interleaved
#: with small blocks that stay: freeing the large ones leaves ~190 MB of holes that free() alone
#: cannot hand back
FRAGMENTED_HEAP = """
import os
import numpy as np
from difftex.memory import return_free_memory

def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

big, keep = [], []
for _ in range(3000):
    block = np.empty(8192)
    block.fill(1.0)
    big.append(block)
    keep.append(np.ones(16))
del big
freed = rss_mb()
asked = return_free_memory()
print(asked, freed, rss_mb())
"""


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)
def test_freed_heap_memory_goes_back_to_the_system():
    proc = subprocess.run(
        [sys.executable, "-c", FRAGMENTED_HEAP], capture_output=True, text=True, check=True
    )
    asked, freed, trimmed = proc.stdout.split()
    assert asked == "True"
    assert float(freed) - float(trimmed) > 120  # of the ~190 MB of holes


def test_without_malloc_trim_nothing_is_asked(monkeypatch):
    from difftex import memory

    monkeypatch.setattr(memory, "_malloc_trim", lambda: None)
    assert memory.return_free_memory() is False
