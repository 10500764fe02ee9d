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
