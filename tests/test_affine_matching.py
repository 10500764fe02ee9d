"""Affine-invariant (ASIFT) matching for grazing views: ``affine: fallback`` on matcher.sift and
matcher.guided, on simulated captures whose true homographies are known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.artifacts import Selection
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import project_points
from difftex.plugins.align.guided import GuidedSiftMatcher
from difftex.plugins.align.matcher import SiftMatcher, obliquity_deg
from difftex.stage import StageContext

GRAZING = {"trajectory.elevation_deg": [15, 30]}


def error_px(capture, i, H):
    """Mean distance (reference px) over the material between H and the true homography."""
    mask = cv2.imread(str(capture.truth.root / "material_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    ys, xs = np.nonzero(mask)
    pts = np.column_stack([xs, ys])[::25].astype(np.float64)
    true = np.asarray(capture.truth.homographies[i], np.float64)
    return float(
        np.linalg.norm(
            project_points(H, project_points(np.linalg.inv(true), pts)) - pts, axis=1
        ).mean()
    )


def align(matcher, capture, **params):
    ctx = StageContext("align", matcher.defaults() | params, seed=0)
    selection = Selection(list(range(len(capture.frames))))
    return matcher().run(ctx, capture=capture, selection=selection)["alignment"]


def within_1px(capture, alignment):
    return [
        i for i in alignment.aligned if i and error_px(capture, i, alignment.homographies[i]) < 1.0
    ]


@pytest.fixture(scope="module")
def grazing(sim_capture_factory):
    """The studio tiles seen from 15-30 degrees above the plane (60-75 from the normal)."""
    return open_capture(sim_capture_factory("studio", sets=GRAZING))


def test_grazing_views_lost_by_sift_recovered_by_affine(grazing):
    """From 15-30 degrees elevation plain SIFT aligns none of the 12 frames (0-7 matches pass
    the ratio test); with the affine fallback all 12 are aligned, 10 within 1 px of the truth
    (measured 0.08-0.64 px; the two others 1.2 and 2.0 px, with 26-76 inliers)."""
    assert min(obliquity_deg(f.orientation) for f in grazing.frames[1:]) > 55
    with pytest.raises(StageError, match="none of the 12 selected frames"):
        align(SiftMatcher, grazing)
    recovered = align(SiftMatcher, grazing, affine="fallback")
    assert len(recovered.aligned) - 1 >= 11
    assert len(within_1px(grazing, recovered)) >= 9
    for i in recovered.aligned[1:]:
        assert recovered.info[i]["affine_used"] is True
        assert recovered.info[i]["affine_reason"] == "plain fit failed"
        assert len(recovered.inliers[i]) == recovered.info[i]["n_inliers"]


def test_guided_matcher_with_affine_fallback(grazing):
    """matcher.guided: neither SIFT nor the prior-plus-correlation candidate aligns these
    frames; with the affine fallback at least 9 are within 1 px."""
    with pytest.raises(StageError, match="none of the 12 selected frames"):
        align(GuidedSiftMatcher, grazing)
    guided = align(GuidedSiftMatcher, grazing, affine="fallback")
    assert len(within_1px(grazing, guided)) >= 9


def test_fallback_only_for_oblique_frames(grazing):
    """The frames are 60-75 degrees from the normal: with affine_min_obliquity_deg 80 the
    fallback tries none of them, and nothing is aligned."""
    with pytest.raises(StageError, match="none of the 12 selected frames"):
        align(SiftMatcher, grazing, affine="fallback", affine_min_obliquity_deg=80.0)


def test_fallback_on_the_everyday_capture(sim_capture):
    """The small studio capture (35-80 degrees elevation, 320 x 240): plain SIFT drops 4 of 12
    frames, those 41-53 degrees from the normal; the fallback tries exactly those (the others
    have fewer than 50 inliers too, but are within 40 degrees of the normal) and recovers
    them within 2 px of the truth (measured 0.08, 0.22, 1.54, 1.61 px, before any ECC); every
    frame plain SIFT aligned keeps its homography."""
    capture = open_capture(sim_capture)
    plain = align(SiftMatcher, capture)
    fallback = align(SiftMatcher, capture, affine="fallback")
    lost = sorted(set(range(1, len(capture.frames))) - set(plain.aligned))
    assert len(lost) >= 2
    assert fallback.aligned == list(range(len(capture.frames)))
    for i in plain.aligned:
        np.testing.assert_array_equal(plain.homographies[i], fallback.homographies[i])
        assert "affine_reason" not in fallback.info[i]
    for i in lost:
        assert fallback.info[i]["affine_used"] is True
        assert obliquity_deg(capture.frames[i].orientation) >= 40
        assert error_px(capture, i, fallback.homographies[i]) < 2.0


def test_debug_picture_skips_affine_fits(grazing):
    """With debug pictures on, frames kept on affine features do not go into the matches
    picture (their inliers index the affine reference features, and they keep no working
    image: the picture used to fail in cv2.cvtColor). Here every frame is an affine fit, so
    there is no picture and the alignment is that of a run without debug pictures."""
    pictures = {}
    ctx = StageContext(
        "align",
        SiftMatcher.defaults() | {"affine": "fallback"},
        seed=0,
        debug_writer=lambda name, image: pictures.setdefault(name, image),
    )
    selection = Selection(list(range(len(grazing.frames))))
    out = SiftMatcher().run(ctx, capture=grazing, selection=selection)["alignment"]
    assert pictures == {} and "debug_frame" not in ctx.record
    plain = align(SiftMatcher, grazing, affine="fallback")
    assert out.aligned == plain.aligned
    for i in out.aligned:
        np.testing.assert_array_equal(out.homographies[i], plain.homographies[i])
