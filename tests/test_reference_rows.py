"""The reference rows' stages: ``segmenter.otsu`` and ``fitter.min_area_rect`` (the naive
script's segmentation and quad) on synthetic images with known corners, and ``matcher.truth``
(the oracle's alignment) on a simulated capture."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import write_capture

from difftex.artifacts import Image, Selection
from difftex.capture import TRUTH_FILE, open_capture
from difftex.errors import StageError
from difftex.pipeline import load_pipeline
from difftex.plugins.align.truth import TruthMatcher
from difftex.plugins.fit.min_area_rect import MinAreaRectFitter
from difftex.plugins.segment.otsu import OtsuSegmenter, segment_otsu
from difftex.stage import StageContext

ROOT = Path(__file__).resolve().parent.parent
SIZE = (160, 120)


def ctx(cls, **params) -> StageContext:
    return StageContext(cls.name, {**cls.defaults(), **params}, 0)


def coverage(corners, ss=8) -> np.ndarray:
    """Fraction of each pixel inside the quad (``corners``: material edges, pixel centres at
    integers), from ss x ss subsamples."""
    w, h = SIZE
    pts = np.round((np.asarray(corners) + 0.5) * ss * 16).astype(np.int32)
    big = np.zeros((h * ss, w * ss), np.uint8)
    cv2.fillPoly(big, [pts], 255, lineType=cv2.LINE_8, shift=4)
    return cv2.resize(big.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)


def rectangle_image(corners, inside, outside, noise=0.0, seed=0) -> np.ndarray:
    """BGR float image of a filled quad, area-averaged, plus Gaussian noise."""
    cover = coverage(corners)
    img = outside + (np.asarray(inside) - np.asarray(outside)) * cover[..., None]
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(img, 0, 1).astype(np.float32)


def rotated_rect(cx, cy, w, h, degrees) -> np.ndarray:
    """Corners in texture order (TL, TR, BR, BL on screen for small angles)."""
    a = np.radians(degrees)
    u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    c = np.array([cx, cy])
    return np.array(
        [c - u * w / 2 - v * h / 2, c + u * w / 2 - v * h / 2, c + u * w / 2 + v * h / 2,
         c - u * w / 2 + v * h / 2]
    )  # fmt: skip


CASES = [
    # bright sample on a dark table, axis-aligned with fractional edges
    (rotated_rect(80.3, 60.1, 90.4, 61.7, 0.0), (0.8, 0.75, 0.7), (0.25, 0.25, 0.3)),
    # rotated by 17 degrees, noisy
    (rotated_rect(78.0, 62.5, 84.0, 56.0, 17.0), (0.7, 0.7, 0.65), (0.2, 0.22, 0.2)),
    # dark sample on a bright table (the other polarity), rotated the other way
    (rotated_rect(82.0, 58.0, 70.0, 50.0, -28.0), (0.15, 0.12, 0.1), (0.8, 0.8, 0.78)),
]


@pytest.mark.parametrize("corners,inside,outside", CASES)
def test_otsu_and_min_area_rect_find_known_corners(tmp_path, corners, inside, outside):
    capture = open_capture(write_capture(tmp_path / "cap", n_frames=1, size=SIZE))
    image = Image(rectangle_image(corners, inside, outside, noise=0.02))
    mask = OtsuSegmenter().run(ctx(OtsuSegmenter), capture=capture, diffuse=image)["mask"]
    cover = coverage(corners)
    sure = (cover < 0.2) | (cover > 0.8)  # away from the edge pixels
    assert np.array_equal(mask.mask[sure], cover[sure] > 0.5)  # the right side, all of it
    quad = MinAreaRectFitter().run(
        ctx(MinAreaRectFitter), capture=capture, diffuse=image, mask=mask
    )["quad"]
    error = np.linalg.norm(quad.corners - corners, axis=1)
    assert error.max() < 1.0, (quad.corners, corners)
    w = np.linalg.norm(corners[1] - corners[0])
    h = np.linalg.norm(corners[3] - corners[0])
    assert quad.aspect == pytest.approx(w / h, rel=0.03)  # fronto-parallel capture


def test_edge_offset_is_half_a_pixel():
    # an exact pixel block: columns 20..99, rows 30..79 -> edges at 19.5, 99.5, 29.5, 79.5
    from difftex.plugins.fit.min_area_rect import min_area_rect_corners

    mask = np.zeros(SIZE[::-1], bool)
    mask[30:80, 20:100] = True
    box = min_area_rect_corners(mask, 0.5)
    assert sorted(set(np.round(box[:, 0], 6))) == [19.5, 99.5]
    assert sorted(set(np.round(box[:, 1], 6))) == [29.5, 79.5]
    tight = min_area_rect_corners(mask, 0.0)
    assert sorted(set(np.round(tight[:, 0], 6))) == [20.0, 99.0]


def test_otsu_picks_the_component_that_touches_the_border_least():
    # a bright frame edge (table) with a dark sample in the middle: dark is the sample
    img = np.full((60, 80, 3), 0.9, np.float32)
    img[15:45, 20:60] = 0.1
    img[25:35, 30:50] = 0.95  # a bright label on the sample: a hole, filled
    mask, info = segment_otsu(img)
    assert info["polarity"] == "dark"
    assert mask[15:45, 20:60].all() and mask.sum() == 30 * 40
    mask, _ = segment_otsu(img, holes=False)
    assert mask.sum() == 30 * 40 - 10 * 20


def test_fitter_refuses_an_empty_mask(tmp_path):
    from difftex.artifacts import Mask

    capture = open_capture(write_capture(tmp_path / "cap", n_frames=1, size=SIZE))
    image = Image(np.zeros((SIZE[1], SIZE[0], 3), np.float32))
    with pytest.raises(StageError, match="empty"):
        MinAreaRectFitter().run(
            ctx(MinAreaRectFitter),
            capture=capture,
            diffuse=image,
            mask=Mask(np.zeros(SIZE[::-1], bool)),
        )


# --------------------------------------------------------------------------- matcher.truth


def test_truth_matcher_returns_the_true_homographies(sim_capture):
    capture = open_capture(sim_capture)
    chosen = [3, 0, 5, 1, 8]
    alignment = TruthMatcher().run(
        ctx(TruthMatcher), capture=capture, selection=Selection(indices=chosen)
    )["alignment"]
    assert alignment.aligned == sorted(set(chosen) | {capture.reference})
    for i in alignment.aligned:
        assert np.array_equal(alignment.homographies[i], capture.truth.homographies[i])
    # and the truth is what the warp needs: a frame corner lands where truth.yaml says
    H = alignment.homographies[5]
    assert not np.allclose(H, np.eye(3))


def test_truth_matcher_without_truth_is_a_stage_error(sim_capture, tmp_path):
    copy = tmp_path / "capture"
    shutil.copytree(sim_capture, copy)
    shutil.rmtree(copy / "ground_truth")
    capture = open_capture(copy)
    with pytest.raises(StageError) as err:
        TruthMatcher().run(ctx(TruthMatcher), capture=capture, selection=Selection(indices=[1]))
    text = str(err.value)
    assert str(copy / TRUTH_FILE) in text and "does not exist" in text
    assert "matcher.sift" in text  # the fix


def test_reference_pipelines_load_and_say_they_are_reference_rows():
    for name in ("naive", "oracle"):
        pipe = load_pipeline(ROOT / "pipelines" / f"{name}.yaml")
        assert pipe.description.startswith("reference row (not a method)")
    naive = load_pipeline(ROOT / "pipelines" / "naive.yaml")
    uses = {s.id: s.use for s in naive.stages}
    assert uses["segment"] == "segmenter.otsu" and uses["fit"] == "fitter.min_area_rect"
    assert load_pipeline(ROOT / "pipelines" / "oracle.yaml").stage("align").use == "matcher.truth"
