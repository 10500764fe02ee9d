"""Threads for per-frame and per-row work.

OpenCV and numpy release the GIL inside their loops (decoding, warping, filtering, sorting), so
on a machine with several cores a stage gets them to work at once by running such calls in a
few threads. The helpers here keep what a stage computes independent of the thread count:
:func:`map_in_order` yields results in the items' order (the caller's accumulation order is
unchanged) and keeps only a few results in flight (memory stays bounded), and
:func:`row_chunks` splits per-pixel work into row ranges that threads fill side by side.
OpenCV calls whose bits depend on its own striping (warps) run inside
:func:`opencv_single_threaded`.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def worker_count(jobs: int, limit: int | None = None) -> int:
    """Threads for ``jobs`` independent jobs: one per CPU core (``os.cpu_count``), at most
    ``limit`` and ``jobs``, at least 1."""
    workers = os.cpu_count() or 1
    if limit is not None:
        workers = min(workers, limit)
    return max(1, min(workers, jobs))


def map_in_order(
    fn: Callable[[T], R], items: Iterable[T], workers: int | None = None
) -> Iterator[R]:
    """``fn(item)`` for each item, computed in ``workers`` threads (default: one per core) and
    yielded in the items' order; at most ``workers`` results wait beyond the one the caller
    holds, so a slow consumer never makes every result pile up in memory. With one worker the
    calls run one after another in the caller's thread. An exception in ``fn`` is raised at
    its item; the items not yet started are then cancelled."""
    items = list(items)
    workers = worker_count(len(items)) if workers is None else max(1, int(workers))
    if workers == 1 or len(items) <= 1:
        for item in items:
            yield fn(item)
        return
    pool = ThreadPoolExecutor(max_workers=workers)
    pending: deque = deque()
    try:
        it = iter(items)
        for item in it:
            pending.append(pool.submit(fn, item))
            if len(pending) >= workers:
                break
        while pending:
            result = pending.popleft().result()
            for item in it:
                pending.append(pool.submit(fn, item))
                break
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def row_chunks(rows: int, workers: int | None = None, min_rows: int = 16) -> list[slice]:
    """``rows`` split into at most ``workers`` (default: one per core) consecutive slices of at
    least ``min_rows`` rows each (one slice when there are too few rows to split)."""
    workers = worker_count(max(1, rows // max(1, min_rows))) if workers is None else workers
    workers = max(1, min(int(workers), max(1, rows // max(1, min_rows))))
    bounds = [round(k * rows / workers) for k in range(workers + 1)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def fill_rows(fn: Callable[[slice], None], rows: int, workers: int | None = None) -> None:
    """``fn(rows_slice)`` for each of :func:`row_chunks` of ``rows``, in threads; ``fn`` writes
    its rows of the caller's output itself (per-pixel work: the result is the one-thread
    result, whatever the split). Exceptions propagate."""
    chunks = row_chunks(rows, workers)
    if len(chunks) == 1:
        fn(chunks[0])
        return
    with ThreadPoolExecutor(max_workers=len(chunks)) as pool:
        for future in [pool.submit(fn, chunk) for chunk in chunks]:
            future.result()


@contextmanager
def opencv_single_threaded():
    """OpenCV's own thread pool off (``cv2.setNumThreads(1)``) inside the block, as it was
    after.

    Why: OpenCV splits a warp into stripes across its threads, and the stripes' bounds change
    the last bit of some warped pixels; a warp called from several Python threads at once gets
    stripes that depend on which thread reached OpenCV's pool first, so the same run could
    give different bits. With one OpenCV thread each warp is one stripe: the same bits in every
    run and on every machine, while the Python threads keep the cores busy."""
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


__all__ = ["worker_count", "map_in_order", "row_chunks", "fill_rows", "opencv_single_threaded"]
