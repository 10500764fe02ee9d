"""Frames are decoded once and streamed (issue 15): the grey thumbnails the matcher keeps are
exactly what the scorer would compute, threads change no score, and the bounded frame cache
keeps the reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.artifacts import Alignment
from difftex.capture import open_capture
from difftex.imaging import as_grey
from difftex.plugins.score.ncc import NccScorer, ReferenceGrid, ScorerConfig, score_aligned


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    from difftex.simulator.testing import make_capture

    return make_capture(
        None, "studio", cache=True, camera__width=800, camera__height=600, trajectory__frames=5
    )


def test_grey_thumbnail_is_the_scorers_reduction(capture_dir):
    cap = open_capture(capture_dir)
    size = cap.thumbnail_size()
    assert max(size) == 640
    expected = cv2.resize(as_grey(cap.load(2)), size, interpolation=cv2.INTER_AREA)
    primed = cap.grey_thumbnail(2, size, as_grey(cap.load(2)))
    assert np.array_equal(primed, expected)
    assert cap.grey_thumbnail(2, size) is primed  # kept: no second decode
    assert np.array_equal(open_capture(capture_dir).grey_thumbnail(2, size), expected)
    assert not primed.flags.writeable
    other = cap.grey_thumbnail(2, (200, 150))  # another size: computed, not kept
    assert other.shape == (150, 200) and (2, (200, 150)) not in cap._thumbs


def test_scores_do_not_depend_on_threads_or_thumbnails(capture_dir):
    cap = open_capture(capture_dir)
    truth = {i: np.asarray(H) for i, H in enumerate(cap.truth.homographies) if H is not None}
    alignment = Alignment(homographies=truth, dropped={}, info={})
    config = ScorerConfig.from_params(NccScorer.defaults())
    frames = [i for i in truth if i != cap.reference]
    one = score_aligned(open_capture(capture_dir), alignment, frames, config, threads=1)
    two = score_aligned(cap, alignment, frames, config, threads=2)
    # Equal to the last bits OpenCV leaves free: cv2.warpPerspective's coordinates depend on
    # how its own thread pool splits the rows, and two warps at once split differently from one
    # alone (measured: NCC differences of 1e-13, none in the masks or overlaps).
    assert one[1:] == two[1:]
    assert one[0] == pytest.approx(two[0], rel=1e-12, abs=0)
    grid = ReferenceGrid(cap.load(cap.reference), config.working_size, config.glare_rule())
    for i in frames:  # the full-resolution path of the reference function agrees
        value, cover = grid.score(cap.load(i), truth[i])
        assert value == pytest.approx(one[0][i], rel=1e-12, abs=0)
        assert round(cover, 4) == one[1][i]


def test_frame_cache_keeps_the_reference_and_the_first_frames(capture_dir, monkeypatch):
    """The cache keeps the reference and the first frames that fit: a second pass over the
    frames in the same order (as the next stage makes) finds those, where least-recently-used
    eviction would find none."""
    cap = open_capture(capture_dir)
    frame_mb = cap.width * cap.height * 3 / 2**20
    monkeypatch.setenv("DIFFTEX_FRAME_CACHE_MB", str(3.5 * frame_mb))
    others = [i for i in range(len(cap.frames)) if i != cap.reference]
    for i in others:
        cap.load(i)
    assert list(cap._decoded) == others[:3]
    cap.load(cap.reference)  # always kept: it takes the place of the latest frame
    assert list(cap._decoded) == [*others[:2], cap.reference]
    for i in others:
        cap.load(i)
    assert list(cap._decoded) == [*others[:2], cap.reference]
    mine = cap.load_raw(others[0])  # a cached frame comes as the caller's own copy
    mine[:] = 0
    assert cap.load_raw(others[0]).any()


def test_previews_are_kept_at_decode_for_report_html(capture_dir):
    cap = open_capture(capture_dir)
    raw = cap.load_raw(1)
    assert 1 in cap._previews  # made while decoding: report.html decodes nothing again
    preview, why = cap.try_preview(1)
    assert why is None and max(preview.shape[:2]) == 320 and preview.dtype == raw.dtype
    # area-averaged as a one-step INTER_AREA resize would be, up to the cells' weighting
    direct = cv2.resize(raw, preview.shape[1::-1], interpolation=cv2.INTER_AREA)
    difference = np.abs(preview.astype(np.float64) - direct)
    assert difference.mean() < 1.0 and np.percentile(difference, 99) < 8
    fresh, _ = open_capture(capture_dir).try_preview(2)  # never decoded: decoded now
    assert fresh.shape == preview.shape


def _jpeg(path, width=1296, height=972, quality=92):
    """A smooth colour picture with some texture, as a JPEG file."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    picture = np.stack(
        [128 + 90 * np.sin(xs / 37.0), 128 + 90 * np.cos(ys / 23.0), 64 + (xs + ys) / 40.0],
        axis=-1,
    )
    ok, data = cv2.imencode(
        ".jpg", np.clip(picture, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    path.write_bytes(data.tobytes())
    return path


def test_a_jpeg_preview_is_decoded_at_a_reduced_scale_like_the_full_picture(tmp_path):
    """report.html's frames never decoded by the run: a JPEG is decoded by libjpeg at 1/2, 1/4
    or 1/8 scale (long side still at least the preview's), and shrinks to the same preview as
    the whole decode does, to about a level."""
    from difftex.capture import PREVIEW_LONG_SIDE, _shrink_by_area
    from difftex.errors import FrameError
    from difftex.imageio import read_image, read_preview

    path = _jpeg(tmp_path / "frame.jpg")
    reduced = read_preview(path, PREVIEW_LONG_SIDE, (1296, 972))
    assert reduced is not None and reduced.shape == (243, 324, 3)  # 1/4: 324 >= 320 > 162
    size = (320, 240)
    whole = _shrink_by_area(read_image(path), size).astype(np.float64)
    difference = np.abs(_shrink_by_area(reduced, size) - whole)
    assert difference.mean() < 1.0 and difference.max() < 6
    # another size than the capture's, or a damaged file: None, decoded whole by the caller
    assert read_preview(path, PREVIEW_LONG_SIDE, (1280, 960)) is None
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 40] = b"\xff\xd3" * 20  # stray restart markers
    (tmp_path / "damaged.jpg").write_bytes(bytes(data))
    assert read_preview(tmp_path / "damaged.jpg", PREVIEW_LONG_SIDE, (1296, 972)) is None
    with pytest.raises(FrameError, match="damaged JPEG"):  # what the whole decode then says
        read_image(tmp_path / "damaged.jpg")
    (tmp_path / "cut.jpg").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(FrameError, match="truncated"):  # the container checks still hold
        read_preview(tmp_path / "cut.jpg", PREVIEW_LONG_SIDE, (1296, 972))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_grey_of_a_stored_frame_is_as_grey_of_its_float_frame_bit_for_bit(dtype):
    """Capture.load_grey converts the stored frame in bands of rows (no float colour frame):
    the same float32 values as the float path every stage used before, last bits included,
    with a last band shorter than the others."""
    from difftex.imageio import to_float
    from difftex.imaging import GREY_BAND_ROWS, grey_of_stored

    rng = np.random.default_rng(3)
    peak = np.iinfo(dtype).max
    frame = rng.integers(0, peak, (2 * GREY_BAND_ROWS + 7, 97, 3), dtype=dtype, endpoint=True)
    np.testing.assert_array_equal(grey_of_stored(frame), as_grey(to_float(frame)))


def test_load_grey_is_the_grey_of_load(capture_dir):
    cap = open_capture(capture_dir)
    np.testing.assert_array_equal(cap.load_grey(3), as_grey(cap.load(3)))
