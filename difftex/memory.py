"""Hands the heap's free memory back to the operating system between stages.

glibc keeps memory that numpy and OpenCV freed (a 5 MP frame's float copy is 60 MB) in its
heaps for reuse, one heap per thread that allocated (the matcher's and ECC's thread pools), so
a run's resident size grows towards the sum of every stage's peak rather than staying near the
largest. ``malloc_trim(0)`` returns the free pages of every heap: measured on 30 frames of
5 MP with default.yaml, the resident size after the align stage drops from 467 to 322 MB and
the run's peak from 1.04 to 0.87 GB, for a few milliseconds per call. Elsewhere than glibc
(macOS, Windows, musl) there is nothing to call and this does nothing.
"""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none."""
    import ctypes  # here: the CLI's start does not pay for it

    try:
        trim = ctypes.CDLL(None).malloc_trim  # the process's own symbols hold the C library's
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def return_free_memory() -> bool:
    """Give the C heap's free pages back to the system; whether anything could be asked."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
