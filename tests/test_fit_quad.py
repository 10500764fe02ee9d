"""The fitter's free-quadrilateral step (``refine_quad``, :func:`coarse_quad`): a rectangle
projected with a wrong IMU orientation misses one corner of the sample by several px; the four
edges fitted as free lines to the mask's boundary reach all four (tests/fitter_views.py builds
the views, whose corners are known exactly).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fitter_views import corner_distances, fit, make_view, perturbed

import difftex
from difftex.metrics import quad_mask
from difftex.plugins.fit.edges import _boundary_points, coarse_quad, refine_corners

#: a 640x480 view (f = 600) of the 0.2 x 0.15 m sample, tilted and turned
VIEW = dict(tilt=40, yaw=10, angle=0.2, size=(640, 480), f=600.0)


def _inset_start(view, far: int = 1, far_px: float = 8.0, near_px: float = 0.6):
    """What a rectangle projected with a wrong orientation gives: corners inside the true ones,
    one of them (``far``) ``far_px`` px towards the centre, the others ``near_px``."""
    c = view.corners
    towards = c.mean(axis=0) - c
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    amount = np.full(4, near_px)
    amount[far] = far_px
    return c + amount[:, None] * towards


# ---------------------------------------------------------------------------- the stage


@pytest.mark.parametrize("degrees,seed", [(5.0, 3), (4.0, 0)])
def test_free_quad_reaches_the_corner_a_misoriented_rectangle_misses(tmp_path, degrees, seed):
    """The IMU orientation off by 4-5 degrees: the annealed rectangle's worst corner is 7-10 px
    inside; with the free quadrilateral every corner is within 0.3 px, without it the fine
    refinement (3 px search) cannot close the gap, unless it searches an edge it could not
    place again twice as far (refine_retry_factor 2), which gets within a pixel."""
    view = make_view(**VIEW)
    q = perturbed(view.q, degrees, seed=seed)
    quad, ctx = fit(tmp_path / "on", view, orientation=q)
    annealed = corner_distances(np.array(ctx.record["annealed_corners"]), view.corners)[0]
    assert 7.0 <= annealed.max() <= 10.5, annealed
    d, _ = corner_distances(quad.corners, view.corners)
    assert d.max() < 0.3, d
    assert ctx.record["refine"]["quad"]["accepted"] is True
    plain, ctx_plain = fit(tmp_path / "off", view, orientation=q, refine_quad=False)
    d_plain, _ = corner_distances(plain.corners, view.corners)
    assert d_plain.max() > 5.0, d_plain
    assert "quad" not in ctx_plain.record["refine"]
    wider, ctx_wider = fit(
        tmp_path / "wider", view, orientation=q, refine_quad=False, refine_retry_factor=2.0
    )
    assert corner_distances(wider.corners, view.corners)[0].max() < 1.0
    assert any(e.get("search_px") == 6.0 for e in ctx_wider.record["refine"]["edges"])


# ---------------------------------------------------------------------------- the coarse step


def test_boundary_points_are_unbiased_on_a_straight_edge():
    """Crack midpoints of a half-plane mask at a sub-pixel offset lie on the edge on average
    (a pixel contour's centres would be half a pixel inside)."""
    h, w = 60, 80
    ys, xs = np.mgrid[0:h, 0:w]
    n = np.array([np.cos(0.3), np.sin(0.3)])
    edge = 30.37
    mask = xs * n[0] + ys * n[1] < edge
    pts = _boundary_points(mask)
    interior = (pts[:, 0] > 1) & (pts[:, 0] < w - 2) & (pts[:, 1] > 1) & (pts[:, 1] < h - 2)
    assert interior.sum() > 50
    assert abs(float((pts[interior] @ n).mean()) - edge) < 0.05


def test_coarse_quad_of_an_inset_start_is_the_true_quad():
    view = make_view(**VIEW)
    start = _inset_start(view)
    corners, info = coarse_quad(view.mask, start, 3.0)
    assert info["accepted"] is True
    assert corner_distances(corners, view.corners)[0].max() < 0.3
    # the fine refinement starts there and stays within its search
    refined, rinfo = refine_corners(view.image, view.mask, start, 3.0, quad=True)
    assert "rejected" not in rinfo and rinfo["quad"]["accepted"] is True
    assert corner_distances(refined, view.corners)[0].max() < 0.3
    cropped, cinfo = refine_corners(view.image, view.mask, start, 3.0, quad=True, crop=True)
    np.testing.assert_array_equal(cropped, refined)  # the OpenCL fitter's refinement
    assert cinfo == rinfo
    without, _ = refine_corners(view.image, view.mask, start, 3.0)
    assert corner_distances(without, view.corners)[0].max() > 5.0
    # searching the edges it misses at 3 px again at 6 px reaches them, to within a pixel (one
    # pass from a turned start, not the quad's two)
    wider, winfo = refine_corners(view.image, view.mask, start, 3.0, retry_factor=2.0)
    assert 0.3 < corner_distances(wider, view.corners)[0].max() < 1.0
    assert any(e.get("search_px") == 6.0 for e in winfo["edges"]), winfo


def test_a_notch_in_one_edge_does_not_pull_its_line():
    """An occlusion 5 px deep over 4 % of an edge: its boundary points are outliers the Huber
    line and the second pass drop (a least-squares line through them would move 0.2 px); the
    quad still reaches the true corners."""
    view = make_view(**VIEW, notch=(0.0, 0.008, 0.006))
    clean = make_view(**VIEW)
    lost = clean.mask & ~view.mask
    assert lost.sum() > 30 and np.ptp(np.nonzero(lost)[0]) >= 4  # a real notch, 5 px deep
    start = _inset_start(view, far=2)
    corners, info = coarse_quad(view.mask, start, 3.0)
    assert info["accepted"] is True
    reference, _ = coarse_quad(clean.mask, start, 3.0)
    assert np.abs(corners - reference).max() < 0.15
    assert corner_distances(corners, view.corners)[0].max() < 0.3
    refined, _ = refine_corners(view.image, view.mask, start, 3.0, quad=True)
    assert corner_distances(refined, view.corners)[0].max() < 0.3


def test_background_taken_for_material_does_not_pull_the_line():
    """A blob of table (image: background) that the mask calls material, attached to one
    edge: its boundary points are outliers; the corners stay on the sample's."""
    view = make_view(**VIEW)
    p, q = view.corners[0], view.corners[1]
    centre = 0.55 * p + 0.45 * q
    blob = np.zeros_like(view.mask, np.uint8)
    cv2.circle(blob, tuple(int(v) for v in np.rint(centre)), 9, 1, -1)
    mask = view.mask | blob.astype(bool)
    assert (mask & ~view.mask).sum() > 80
    start = _inset_start(view, far=3)
    corners, info = coarse_quad(mask, start, 3.0)
    assert info["accepted"] is True
    assert corner_distances(corners, view.corners)[0].max() < 0.3
    refined, _ = refine_corners(view.image, mask, start, 3.0, quad=True)
    assert corner_distances(refined, view.corners)[0].max() < 0.3


def test_a_quad_that_takes_in_background_is_refused():
    """A notch 3 px deep along 40 % of an edge (within the band, beyond the second pass): the
    line follows the majority out to the sample's edge, but that quad's outline would cross
    the notch's background, which the annealed quad kept out: the coarse step is refused and
    the fine refinement starts from the annealed corners as without it."""
    view = make_view(**VIEW, notch=(-0.04, 0.04, 0.0025))
    start = _inset_start(view, far=0, far_px=4.0, near_px=4.0)
    start_mask = quad_mask(view.mask.shape, start)
    assert not (start_mask & ~view.mask).any()  # the start keeps the notch out
    corners, info = coarse_quad(view.mask, start, 3.0)
    assert info["accepted"] is False
    assert info["rejected"].startswith("more background")
    assert info["ring_fraction"][1] < 0.98 <= info["ring_fraction"][0]
    np.testing.assert_array_equal(corners, start)
    refined, rinfo = refine_corners(view.image, view.mask, start, 3.0, quad=True)
    without, winfo = refine_corners(view.image, view.mask, start, 3.0)
    np.testing.assert_array_equal(refined, without)
    assert rinfo["edges"] == winfo["edges"]


def test_a_quad_that_leaves_the_band_is_refused():
    """Background taken for material in a wedge along a whole edge, from a fifth of the band
    to 1.6 times it: the line through its in-band points (more than half the edge) turns out
    of the band at the far corner."""
    view = make_view(**VIEW)
    start = _inset_start(view, far=1, far_px=1.0, near_px=1.0)
    p, q = view.corners[0], view.corners[1]
    outward = (p + q) / 2 - view.corners.mean(axis=0)
    n = np.array([q[1] - p[1], p[0] - q[0]]) / np.linalg.norm(q - p)
    n = n if np.dot(n, outward) > 0 else -n
    band = max(0.05 * np.linalg.norm(np.roll(start, -1, axis=0) - start, axis=1).max(), 6.0)
    wedge = np.array([p, q, q + 1.6 * band * n, p + 0.2 * band * n])
    mask = view.mask | quad_mask(view.mask.shape, wedge)
    corners, info = coarse_quad(mask, start, 3.0)
    assert info["band_px"] == pytest.approx(band, abs=1e-3)
    assert info["accepted"] is False, info
    assert "band" in info["rejected"]
    np.testing.assert_array_equal(corners, start)


# ---------------------------------------------------------------------------- rendered


@pytest.mark.slow
def test_default_pipeline_corners_with_a_noisy_biased_imu(sim_capture_factory, tmp_path):
    """A rendered studio capture whose IMU is off by 1.5 degrees of noise and a 4 degree yaw
    bias: the default pipeline's fitted corners are within half a pixel of the truth."""
    capture = sim_capture_factory("studio", sets={"imu.noise_deg": 1.5, "imu.yaw_bias_deg": 4.0})
    pipeline = Path(__file__).resolve().parents[1] / "pipelines" / "default.yaml"
    errors = {}
    for on in (True, False):
        report = difftex.run(
            pipeline,
            capture=capture,
            out=tmp_path / f"quad-{on}",
            overrides=[f"fit.refine_quad={str(on).lower()}"],
            cache_dir=tmp_path / "cache",
            debug=False,
            report=False,
        )
        errors[on] = report["metrics"]["corner_error_px"]
    print(f"corner_error_px with refine_quad on / off: {errors[True]:.3f} / {errors[False]:.3f}")
    assert errors[True] < 0.5, errors
