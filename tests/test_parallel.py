"""difftex.parallel: results in order, bounded work in flight, rows covered once."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from difftex.parallel import fill_rows, map_in_order, row_chunks, worker_count


def test_map_in_order_yields_in_the_items_order_whatever_finishes_first():
    def slow_for_small(i):
        time.sleep(0.002 * (10 - i))  # the first items finish last
        return i * i

    assert list(map_in_order(slow_for_small, range(10), workers=3)) == [i * i for i in range(10)]


def test_map_in_order_keeps_at_most_workers_results_waiting():
    """A consumer that stops to think never has more than ``workers`` results computed ahead
    of the one it holds: memory stays bounded however many frames a capture has."""
    lock = threading.Lock()
    started = []

    def job(i):
        with lock:
            started.append(i)
        return i

    for taken in map_in_order(job, range(20), workers=2):
        time.sleep(0.01)  # let the pool run as far ahead as it may
        with lock:
            assert max(started) <= taken + 2, (taken, started)


def test_map_in_order_raises_at_the_failing_item_and_starts_no_more():
    started = []

    def job(i):
        started.append(i)
        if i == 3:
            raise ValueError("frame 3 is broken")
        time.sleep(0.005)
        return i

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for value in map_in_order(job, range(50), workers=2):
            got.append(value)
    assert got == [0, 1, 2]
    assert max(started) <= 6  # the rest were never submitted


def test_one_worker_runs_in_the_caller_s_thread():
    caller = threading.get_ident()
    assert list(map_in_order(lambda i: threading.get_ident(), range(3), workers=1)) == [caller] * 3


@pytest.mark.parametrize("rows, workers", [(1, 4), (15, 2), (16, 2), (100, 2), (101, 3), (7, 1)])
def test_row_chunks_cover_every_row_once_in_order(rows, workers):
    chunks = row_chunks(rows, workers)
    covered = np.concatenate([np.arange(rows)[c] for c in chunks])
    assert np.array_equal(covered, np.arange(rows))
    assert len(chunks) <= workers
    assert all(c.stop - c.start >= 16 for c in chunks) or len(chunks) == 1


def test_fill_rows_gives_the_one_thread_result():
    rng = np.random.default_rng(0)
    data = rng.random((30, 203, 5)).astype(np.float32)
    expected = np.sort(data, axis=0)[7]
    out = np.empty((203, 5), np.float32)

    def rows(part):
        out[part] = np.sort(data[:, part], axis=0)[7]

    fill_rows(rows, 203, workers=3)
    assert np.array_equal(out, expected)


def test_worker_count_is_bounded_by_jobs_and_limit():
    assert worker_count(1) == 1
    assert worker_count(0) == 1
    assert worker_count(100, limit=1) == 1
    assert 1 <= worker_count(100) <= 100


def test_warps_in_threads_give_the_bits_of_one_thread_under_opencv_single_threaded():
    """OpenCV's striping changes the last bit of warped pixels, and warps called from several
    threads at once get stripes by timing (measured: 2 of 8 warps differed); with OpenCV's own
    pool off the threads' warps are the one-thread warps, bit for bit, every time."""
    import cv2

    from difftex.geometry import warp_to_reference
    from difftex.parallel import opencv_single_threaded

    rng = np.random.default_rng(0)
    image = rng.random((720, 960, 3), dtype=np.float32)
    homographies = [
        np.array(
            [
                [1 + 1e-3 * rng.standard_normal(), 1e-3 * rng.standard_normal(), -50.3],
                [1e-3 * rng.standard_normal(), 1 + 1e-3 * rng.standard_normal(), -100.7],
                [1e-6 * rng.standard_normal(), 1e-6 * rng.standard_normal(), 1.0],
            ]
        )
        for _ in range(8)
    ]
    before = cv2.getNumThreads()
    with opencv_single_threaded():
        assert cv2.getNumThreads() == 1
        serial = [warp_to_reference(image, H, (850, 300))[0] for H in homographies]
        for _ in range(3):
            threaded = list(
                map_in_order(lambda H: warp_to_reference(image, H, (850, 300))[0], homographies, 2)
            )
            assert all(np.array_equal(a, b) for a, b in zip(serial, threaded))
    assert cv2.getNumThreads() == before


def test_in_every_channel_is_all_over_the_channels_and_the_mask():
    from difftex.imaging import in_every_channel

    rng = np.random.default_rng(4)
    within = rng.random((5, 7, 9, 3)) < 0.8
    where = rng.random((5, 7, 9)) < 0.9
    got = in_every_channel(within, where)
    assert got.dtype == bool and np.array_equal(got, where & within.all(axis=-1))
    assert not np.shares_memory(got, where)
