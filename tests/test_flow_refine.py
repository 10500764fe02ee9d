"""The optical-flow polish brings a coarse feature homography to a tenth of a pixel, and refuses
what it cannot vouch for."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.geometry import project_points
from difftex.plugins.align.matcher import SiftMatcher, match_pair, working_size
from difftex.plugins.align.polish import (
    FlowConfig,
    flow_image,
    reference_corners,
    refine_homography_flow,
)

WIDTH, HEIGHT = 1280, 960


def material(size=(1700, 1300), seed=3) -> np.ndarray:
    """A fine procedural texture (BGR float [0, 1]) with detail at 1-2 px, so precision at full
    resolution is visible."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w, 3), np.float32)
    for sigma, amp in ((1.2, 0.5), (3, 0.7), (9, 0.9)):
        noise = rng.random((h, w, 1)).astype(np.float32)
        img += amp * (cv2.GaussianBlur(noise, (0, 0), sigma)[..., None] - 0.5) * sigma**0.5
    for _ in range(1500):
        shade = float(rng.uniform(-0.35, 0.35))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(2, 20)), int(rng.integers(2, 20)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, (shade,) * 3, -1)
    return np.clip(0.5 + img, 0, 1)


A_REF = np.array([[1.0, 0, -200], [0, 1.0, -170], [0, 0, 1]])
#: an oblique view: perspective, rotation and scale change
A_FRAME = np.array([[0.93, 0.09, -150], [-0.07, 1.02, -120], [6e-5, -3e-5, 1]])
TRUE_H = A_REF @ np.linalg.inv(A_FRAME)  # frame pixels -> reference pixels


def render(tex, A, seed, highlight=None):
    img = cv2.warpPerspective(
        tex, A, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0, 0.008, img.shape).astype(np.float32)
    if highlight is not None:
        yy, xx = np.mgrid[:HEIGHT, :WIDTH]
        cx, cy, r = highlight
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r**2)).astype(np.float32)
        img = img + 1.5 * blob[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def error_px(Ha, Hb) -> float:
    """RMS distance over a grid of reference-visible frame pixels."""
    xx, yy = np.meshgrid(np.linspace(100, WIDTH - 100, 12), np.linspace(100, HEIGHT - 100, 9))
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    return float(
        np.sqrt(np.mean(np.sum((project_points(Ha, pts) - project_points(Hb, pts)) ** 2, axis=1)))
    )


@pytest.fixture(scope="module")
def pair():
    tex = material()
    return render(tex, A_REF, 1), render(tex, A_FRAME, 2, highlight=(700, 420, 90))


def test_polish_brings_a_coarse_sift_homography_to_a_few_hundredths_of_a_pixel(pair):
    reference, frame = pair
    coarse = match_pair(frame, reference, "sift", working_size=200, max_downscale=8, polish="none")
    polished = match_pair(
        frame, reference, "sift", working_size=200, max_downscale=8, polish="flow"
    )
    assert coarse.reason is None and polished.reason is None
    before, after = error_px(coarse.H, TRUE_H), error_px(polished.H, TRUE_H)
    assert polished.info["polished"] is True
    assert polished.info["flow_inliers"] >= 100
    assert before > 0.12, before  # the coarse fit leaves something to polish
    assert after < 0.04, (before, after)


def test_a_highlight_does_not_bias_the_polish(pair):
    """The frame carries a broad highlight, clipped at its centre: tracks there are left out
    and its smooth rise elsewhere is taken out by the high-pass (without it the same pair was
    measured 0.12 px off)."""
    reference, frame = pair
    ref_flow, frame_flow = flow_image(reference), flow_image(frame)
    assert frame_flow.clipped.sum() > 5000 and ref_flow.clipped.sum() == 0
    corners = reference_corners(ref_flow)
    start = TRUE_H @ np.array([[1, 0, 1.5], [0, 1, -1.0], [0, 0, 1]])  # 1.8 px off
    H, info = refine_homography_flow(frame_flow, ref_flow, corners, start, FlowConfig())
    assert H is not None, info
    assert error_px(H, TRUE_H) < 0.05
    assert info["flow_tracks"] < 0.95 * len(corners)  # the clipped centre gave none


def test_flow_on_a_downscaled_copy_returns_a_full_resolution_homography(pair):
    """``flow_size`` below the frame size: tracks are found at half resolution and the result
    must still be expressed in full-resolution pixels."""
    reference, frame = pair
    ref_flow, frame_flow = flow_image(reference, 640), flow_image(frame, 640)
    assert ref_flow.shape == (480, 640)
    start = TRUE_H @ np.array([[1, 0, 1.5], [0, 1, -1.0], [0, 0, 1]])  # 1.8 px off
    assert error_px(start, TRUE_H) > 1.5
    H, info = refine_homography_flow(
        frame_flow,
        ref_flow,
        reference_corners(ref_flow),
        start,
        FlowConfig(levels=2),
        frame_size=(WIDTH, HEIGHT),
    )
    assert H is not None, info
    assert error_px(H, TRUE_H) < 0.1


def test_a_polish_that_moves_too_far_is_refused_and_the_reason_named(pair):
    reference, frame = pair
    ref_flow, frame_flow = flow_image(reference), flow_image(frame)
    corners = reference_corners(ref_flow)
    off = TRUE_H @ np.array([[1, 0, 5.0], [0, 1, 4.0], [0, 0, 1]])  # 6.4 px off
    H, info = refine_homography_flow(
        frame_flow, ref_flow, corners, off, FlowConfig(levels=3, max_shift_px=3.0)
    )
    assert H is None
    assert "flow_max_shift_px" in info["flow_reason"]
    assert info["flow_shift_px"] > 5.5  # it did find the truth, and would not take it
    H, _ = refine_homography_flow(
        frame_flow, ref_flow, corners, off, FlowConfig(levels=3, max_shift_px=10.0)
    )
    assert H is not None and error_px(H, TRUE_H) < 0.05


def test_an_unrelated_frame_finds_no_consistent_flow(pair):
    reference, _ = pair
    other = render(material(seed=11), A_FRAME, 5)
    ref_flow = flow_image(reference)
    H, info = refine_homography_flow(
        flow_image(other), ref_flow, reference_corners(ref_flow), TRUE_H, FlowConfig()
    )
    assert H is None
    assert "flow tracks" in info["flow_reason"] or "fits" in info["flow_reason"]


def test_working_size_never_downscales_beyond_max_downscale():
    p = SiftMatcher.defaults()
    assert working_size(p, 1280, 960) == 640
    assert working_size(p, 4032, 3024) == 1008
    assert working_size(p | {"max_downscale": 8.0}, 4032, 3024) == 640
    assert working_size(p | {"working_size": None}, 4032, 3024) is None
