"""The robust compositor's frame spill (plugins/composite/bands.py): frames decoded once, read
back by rows, and a band warped from only the frame's rows it reads."""

from __future__ import annotations

import numpy as np
import pytest

from difftex.geometry import project_points, warp_to_reference
from difftex.plugins.composite.bands import FrameSpill, source_rows


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_rows_come_back_as_they_were_put(dtype):
    rng = np.random.default_rng(0)
    frames = {i: (rng.random((37, 23, 3)) * 200).astype(dtype) for i in (3, 5)}
    spill = FrameSpill()
    try:
        for i, image in frames.items():
            spill.put(i, image)
        spill.put(3, np.zeros_like(frames[3]))  # a second put of an index changes nothing
        for i, image in frames.items():
            np.testing.assert_array_equal(spill.rows(i), image)
            np.testing.assert_array_equal(spill.rows(i, 10, 21), image[10:21])
            assert spill.rows(i, 0, 1).dtype == image.dtype
        assert spill.rows(4) is None
    finally:
        spill.close()


def test_the_spill_lies_in_the_cache_folder_and_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    spill = FrameSpill.open()
    spill.put(0, np.ones((8, 8, 3), np.uint8))
    assert (tmp_path / "cache" / "spill").is_dir()
    assert list((tmp_path / "cache" / "spill").iterdir()) == []  # unlinked as it was made
    np.testing.assert_array_equal(spill.rows(0, 2, 4), np.ones((2, 8, 3), np.uint8))
    spill.close()


def test_a_spill_falls_back_to_the_temporary_folder(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(blocked))
    spill = FrameSpill.open()
    assert spill is not None
    spill.close()


def test_a_spill_that_cannot_write_keeps_nothing(monkeypatch):
    from difftex.plugins.composite import bands

    def disk_full(*args):
        raise OSError(28, "No space left on device")

    spill = FrameSpill()
    monkeypatch.setattr(bands.os, "pwrite", disk_full)
    spill.put(0, np.ones((4, 4, 3), np.uint8))
    assert spill.rows(0) is None and "No space" in spill.failed
    spill.close()


#: frame -> reference homographies: a shift, a rotation with scale, a strong perspective
HOMOGRAPHIES = [
    np.array([[1.0, 0, 12.3], [0, 1.0, -7.6], [0, 0, 1.0]]),
    np.array([[0.9, -0.3, 40.0], [0.3, 0.9, -20.0], [0, 0, 1.0]]),
    np.array([[1.1, 0.05, -15.0], [0.02, 1.3, -30.0], [0.0004, 0.0011, 1.0]]),
]


@pytest.mark.parametrize("H", HOMOGRAPHIES)
@pytest.mark.parametrize("rows", [(0, 40), (57, 101), (150, 200)])
def test_a_band_warped_from_its_source_rows_is_the_band_warped_from_the_frame(H, rows):
    rng = np.random.default_rng(1)
    width, height = 240, 200
    frame = rng.random((height, width, 3)).astype(np.float32)
    r0, r1 = rows
    c0, c1 = 30, 210
    shift = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
    full, full_ok = warp_to_reference(frame, shift @ H, (c1 - c0, r1 - r0))
    box = source_rows(H, r0, r1, c0, c1, (width, height))
    assert box is not None
    x0, y0, x1, y1 = box
    assert (x1 - x0) * (y1 - y0) < width * height  # a part of the frame, not all of it
    # every pixel of the band reads inside the box (with the bilinear neighbour)
    ys, xs = np.mgrid[r0:r1, c0:c1]
    q = project_points(np.linalg.inv(H), np.column_stack([xs.ravel(), ys.ravel()]))
    inside = (q[:, 0] >= 0) & (q[:, 0] <= width - 1) & (q[:, 1] >= 0) & (q[:, 1] <= height - 1)
    q = q[inside]
    assert np.all(q[:, 0] >= x0) and np.all(np.floor(q[:, 0]) + 1 < x1 + (x1 == width))
    assert np.all(q[:, 1] >= y0) and np.all(np.floor(q[:, 1]) + 1 < y1 + (y1 == height))
    crop = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
    part, part_ok = warp_to_reference(
        np.ascontiguousarray(frame[y0:y1, x0:x1]), shift @ H @ crop, (c1 - c0, r1 - r0)
    )
    np.testing.assert_array_equal(part_ok, full_ok)
    assert np.abs(part - full)[full_ok].max() < 1e-6


def test_no_box_beyond_the_horizon():
    # frame -> reference whose inverse has w = 1 - 0.02 y: reference rows from 50 on lie
    # beyond the frame plane's horizon, and the whole frame is read
    H = np.array([[1.0, 0, 0], [0, 1.0, 0], [0.0, 0.02, 1.0]])
    assert source_rows(H, 0, 200, 0, 100, (100, 200)) is None
    assert source_rows(H, 0, 40, 0, 100, (100, 200)) is not None
