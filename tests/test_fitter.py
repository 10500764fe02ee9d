"""fitter.annealing: projected-rectangle fitting on synthetic views of known rectangles
(tests/fitter_views.py builds them).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from fitter_views import (
    corner_distances,
    fit,
    make_view,
    perturbed,
    reference_frame_refinement,
    srgb_view,
    write_view_capture,
)

from difftex.artifacts import Image, Mask
from difftex.errors import StageError
from difftex.geometry import camera_from_world, plane_homography
from difftex.metrics import quad_mask
from difftex.plugins.composite.exposure import srgb_to_linear
from difftex.plugins.fit.annealing import (
    _kth_true,
    anneal_rectangle,
    dominant_angles,
    material_distance,
    order_corners,
)
from difftex.plugins.fit.edges import _coverage_offsets, refine_corners
from difftex.plugins.fit.rectangle import RectangleProblem, outline_pixels, signed_area
from difftex.plugins.fit.stage import AnnealingFitter
from difftex.stage import StageContext

# ---------------------------------------------------------------------------- unit pieces


def test_outline_is_four_connected_and_closed():
    corners = np.array([[10.2, 5.7], [60.9, 20.3], [50.1, 70.4], [3.3, 40.8]])
    ix, iy = outline_pixels(corners, 100, 100)
    img = np.zeros((100, 100), np.uint8)
    img[iy, ix] = 1
    # the outline separates the inside from the outside for 4-connected paths
    n, labels = cv2.connectedComponents(1 - img, connectivity=4)
    assert n == 3
    assert labels[40, 30] != labels[0, 0]


def test_a_background_pixel_on_the_outline_makes_a_rectangle_infeasible():
    mask = np.ones((100, 120), bool)
    mask[0, :] = False
    problem = RectangleProblem.create(
        mask, np.array([[100.0, 0, 59.5], [0, 100.0, 49.5], [0, 0, 1]])
    )
    state = np.array([0.0, 0.0, 30.0, 20.0, 0.1])
    assert problem.evaluate(state) > 0
    corners = problem.image_corners(state)[0]
    ix, iy = outline_pixels(corners, 120, 100)
    mask[iy[5], ix[5]] = False
    assert problem.evaluate(state) < 0


def test_plane_homography_matches_the_camera_model():
    view = make_view(tilt=40, yaw=25, angle=0.2)
    H = plane_homography(view.K, camera_from_world(view.q))
    # the homography of the true camera differs only by a plane similarity: right angles and
    # side ratios on the plane survive
    plane = np.linalg.solve(H, np.column_stack([view.corners, np.ones(4)]).T).T
    plane = plane[:, :2] / plane[:, 2:]
    sides = np.roll(plane, -1, axis=0) - plane
    assert abs(np.dot(sides[0], sides[1])) < 1e-6 * np.dot(sides[0], sides[0])
    ratio = np.linalg.norm(sides[0]) / np.linalg.norm(sides[1])
    assert ratio == pytest.approx(0.2 / 0.15, rel=1e-6)


def test_dominant_angle_of_a_rotated_rectangle():
    view = make_view(tilt=35, yaw=-20, angle=0.3)
    problem = RectangleProblem.create(view.mask, view.K, camera_from_world(view.q))
    from difftex.plugins.fit.annealing import _contour_on_plane

    angle = dominant_angles(*_contour_on_plane(problem))[0]
    # the plane's axes are the world's up to a rotation the yaw does not change
    assert abs((angle - 0.3 + math.pi / 4) % (math.pi / 2) - math.pi / 4) < math.radians(1.0)


def test_order_corners_is_clockwise_and_top_left_first():
    square = np.array([[10, 10], [10, 50], [50, 50], [50, 10]], np.float64)  # counter-clockwise
    ordered, aspect = order_corners(square, np.eye(3))
    assert signed_area(ordered) > 0
    np.testing.assert_allclose(ordered[0], [10, 10])
    np.testing.assert_allclose(ordered[1], [50, 10])
    wide = np.array([[50, 10], [50, 30], [10, 30], [10, 10]], np.float64)
    ordered, aspect = order_corners(wide, np.eye(3))
    np.testing.assert_allclose(ordered[0], [10, 10])
    assert aspect == pytest.approx(2.0)


@pytest.mark.parametrize("centre", [(0.0, 0.0), (-0.2, 0.0), (0.0, 0.2)])
def test_material_distance_is_the_whole_image_transform(centre):
    mask = make_view(tilt=30, angle=0.3, centre=centre).mask
    full = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    crop, (x0, y0) = material_distance(mask)
    assert crop.shape[0] * crop.shape[1] < 0.7 * mask.size
    inside = np.zeros_like(full)
    inside[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]] = crop
    np.testing.assert_array_equal(inside, full)
    assert material_distance(np.zeros((5, 7), bool))[0].size == 0


def test_kth_true_is_nonzero_in_row_major_order():
    selected = np.random.default_rng(0).random((40, 30)) < 0.2
    ys, xs = np.nonzero(selected)
    ends = np.cumsum(np.count_nonzero(selected, axis=1))
    for k in (0, 1, 17, len(xs) - 1):
        assert _kth_true(selected, ends, k) == (ys[k], xs[k])


@pytest.mark.parametrize("centre", [(0.0, 0.0), (-0.2, 0.0)])
def test_cropped_refinement_gives_the_reference_corners(centre):
    view = make_view(tilt=40, yaw=25, angle=-0.2, centre=centre, size=(640, 480), f=600.0)
    start = view.corners + np.random.default_rng(1).normal(0, 0.7, (4, 2))
    full, info = refine_corners(view.image, view.mask, start, 3.0)
    cropped, info_crop = refine_corners(view.image, view.mask, start, 3.0, crop=True)
    assert np.abs(full - start).max() > 0.3  # the refinement moved them
    np.testing.assert_array_equal(cropped, full)
    assert info_crop == info


# ---------------------------------------------------------------------------- reference function


def test_anneal_rectangle_finds_the_rectangle_without_refinement():
    view = make_view(tilt=30, yaw=10, angle=0.15)
    corners, area, info = anneal_rectangle(view.mask, view.K, camera_from_world(view.q), rng=3)
    d, _ = corner_distances(corners, view.corners)
    assert d.max() < 2.0
    assert len(info["restart_areas"]) == 7 and len(info["acceptance"]) == 7
    assert area >= max(a for a in info["restart_areas"] if a is not None) - 1e-6
    assert not (quad_mask(view.mask.shape, corners) & ~view.mask).any()


@pytest.mark.slow
def test_same_seed_same_result():
    view = make_view(tilt=20, angle=0.4)
    R = camera_from_world(view.q)
    a = anneal_rectangle(view.mask, view.K, R, rng=7)
    b = anneal_rectangle(view.mask, view.K, R, rng=7)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[2]["restart_areas"] == b[2]["restart_areas"]


# ---------------------------------------------------------------------------- the stage


@pytest.mark.parametrize("tilt,yaw,angle", [(0, 0, 0.3), (40, 25, -0.2), (55, -60, 0.6)])
def test_stage_corners_within_a_pixel(tmp_path, tilt, yaw, angle):
    view = make_view(tilt=tilt, yaw=yaw, angle=angle)
    quad, ctx = fit(tmp_path, view)
    d, shift = corner_distances(quad.corners, view.corners)
    assert d.max() < 1.0, d
    assert d.mean() < 0.3, d
    metric = 0.2 / 0.15 if shift % 2 == 0 else 0.15 / 0.2
    assert quad.aspect == pytest.approx(metric, rel=0.01)
    assert signed_area(quad.corners) > 0
    assert ctx.record["projection"] == "reference frame orientation"


@pytest.mark.slow
def test_refinement_improves_the_corners_and_is_recorded(tmp_path):
    view = make_view(tilt=40, yaw=25, angle=-0.2)
    refined, ctx = fit(tmp_path, view)
    plain, ctx_plain = fit(tmp_path / "b", view, refine=False)
    d_ref, _ = corner_distances(refined.corners, view.corners)
    d_plain, _ = corner_distances(plain.corners, view.corners)
    assert d_plain.max() < 2.0
    assert d_ref.mean() < 0.5 * d_plain.mean()
    rec = ctx.record
    assert rec["refine"]["moved"] is True and not ctx_plain.record["refine"]["moved"]
    assert len(rec["restart_areas"]) == 7 and all(0 <= a <= 1 for a in rec["acceptance"])
    np.testing.assert_allclose(rec["corners"], refined.corners)


def test_noisy_imu_orientation_is_absorbed_by_refinement(tmp_path):
    view = make_view(tilt=40, yaw=10, angle=0.2)
    quad, _ = fit(tmp_path, view, orientation=perturbed(view.q, 2.0))
    d, _ = corner_distances(quad.corners, view.corners)
    assert d.max() < 1.0, d


def test_fronto_parallel_without_orientation(tmp_path):
    view = make_view(tilt=0, yaw=0, angle=-0.35)
    quad, ctx = fit(tmp_path, view, orientation=None)
    assert ctx.record["projection"].startswith("fronto-parallel")
    d, _ = corner_distances(quad.corners, view.corners)
    assert d.max() < 1.0, d


def test_corner_zero_is_the_top_left_and_texture_up_is_up(tmp_path):
    view = make_view(tilt=30, yaw=0, angle=0.3)
    quad, _ = fit(tmp_path, view)
    c = quad.corners
    assert (c[0, 1] - c[3, 1]) < 0 and (c[1, 1] - c[2, 1]) < 0  # up edges point up
    assert c[1, 0] > c[0, 0] and c[2, 0] > c[3, 0]  # width runs to the right


def test_shallow_notch_at_the_border_stays_within_tolerance(tmp_path):
    view = make_view(tilt=30, angle=0.1, notch=(-0.02, 0.01, 0.002))
    assert (view.mask != make_view(tilt=30, angle=0.1).mask).sum() > 10
    quad, _ = fit(tmp_path, view)
    d, _ = corner_distances(quad.corners, view.corners)
    assert d.max() < 2.0, d


def test_deep_notch_is_excluded(tmp_path):
    view = make_view(tilt=30, angle=0.1, notch=(-0.02, 0.01, 0.02))
    quad, ctx = fit(tmp_path, view)
    d, _ = corner_distances(quad.corners, view.expected)
    assert d.max() < 2.0, d
    annealed = np.array(ctx.record["annealed_corners"])
    assert not (quad_mask(view.mask.shape, annealed) & ~view.mask).any()
    # the refinement keeps the notched edge where the notch puts it
    assert corner_distances(quad.corners, view.corners)[0].max() > 5.0


@pytest.mark.parametrize("centre,axis,value", [((-0.2, 0.0), 0, -0.5), ((0.0, 0.2), 1, -0.5)])
def test_sample_cut_by_the_image_border_ends_at_the_edge(tmp_path, centre, axis, value):
    view = make_view(tilt=0, angle=0.0, centre=centre)
    assert view.corners[:, axis].min() < -10  # really cut
    expected = view.corners.copy()
    expected[:, axis] = np.maximum(expected[:, axis], value)
    quad, _ = fit(tmp_path, view)
    d, _ = corner_distances(quad.corners, expected)
    assert d.max() < 1.0, d
    assert np.isclose(quad.corners[:, axis], value, atol=1e-6).sum() == 2


def test_debug_picture_shows_the_quad(tmp_path):
    pictures = {}
    view = make_view(tilt=20, angle=0.2)
    fit(tmp_path, view, debug=lambda name, img: pictures.setdefault(name, img))
    pic = pictures["fit-quad"]
    assert pic.shape == view.mask.shape + (3,) and pic.dtype == np.uint8
    green = (pic[..., 1] > 180) & (pic[..., 0] < 100) & (pic[..., 2] < 100)
    assert green.sum() > 300


def test_empty_mask_is_a_stage_error(tmp_path):
    view = make_view()
    view.mask[:] = False
    with pytest.raises(StageError, match="no rectangle"):
        fit(tmp_path, view)


def test_mask_of_another_size_is_a_stage_error(tmp_path):
    view = make_view()
    capture = write_view_capture(tmp_path / "cap", view)
    ctx = StageContext("fit", AnnealingFitter.defaults(), seed=0)
    with pytest.raises(StageError, match="mask"):
        AnnealingFitter().run(
            ctx, capture=capture, diffuse=Image(view.image), mask=Mask(view.mask[:100])
        )


# ---------------------------------------------------------------------------- coverage refinement


@pytest.mark.parametrize("edge,contrast", [(0.3, 1.0), (-0.45, 1.0), (0.1, -1.0), (0.77, 0.4)])
def test_coverage_offsets_place_a_blended_step(edge, contrast):
    """Box-filtered pixels across an edge at ``edge`` (material below it), linear blends of
    two colours, sampled bilinearly along the normal: the area puts the edge back (to 0.04
    px: the +-1 px window cuts the interpolated ramp's ends where the edge is off-centre)."""
    x = np.arange(-12, 13, dtype=np.float64)  # pixel centres
    alpha = np.clip(edge - (x - 0.5), 0.0, 1.0)  # material fraction
    b, s = np.array([0.2, 0.3, 0.1]), np.array([0.2, 0.3, 0.1]) + contrast * 0.3
    pixels = alpha[:, None] * s + (1 - alpha[:, None]) * b
    offsets = np.arange(-6, 6.001, 0.25)
    profile = np.stack([np.interp(offsets, x, pixels[:, c]) for c in range(3)], axis=1)
    values = np.repeat(profile[None], 2, axis=0).astype(np.float32)
    blocked = np.zeros(values.shape[:2], bool)
    usable, found = _coverage_offsets(values, blocked, offsets, np.array([edge + 0.4, edge - 0.3]))
    assert usable.all()
    np.testing.assert_allclose(found, edge, atol=0.04)
    blocked[:, np.abs(offsets - edge) < 0.5] = True  # a clipped pixel at the edge
    assert not _coverage_offsets(values, blocked, offsets, np.array([edge, edge]))[0].any()


def test_coverage_refinement_is_unbiased_where_the_gradient_is_not():
    """A bright sample on a dark table, sRGB-encoded: a half-covered pixel's encoded value is
    well above the two sides' encoded midpoint, so the derivative's peak (on the encoded image)
    lies outside the edge; the area in linear radiance does not."""
    view = make_view(tilt=40, yaw=25, angle=-0.2)
    image = srgb_view(view)
    start = view.corners + np.random.default_rng(1).normal(0, 0.7, (4, 2))
    gradient, _ = refine_corners(image, view.mask, start, 3.0)
    coverage, info = refine_corners(
        image, view.mask, start, 3.0, method="coverage", to_linear=srgb_to_linear
    )
    assert corner_distances(gradient, view.corners)[0].mean() > 0.12
    assert corner_distances(coverage, view.corners)[0].max() < 0.04
    assert [e["estimator"] for e in info["edges"]] == ["coverage"] * 4
    cropped, info_crop = refine_corners(
        image, view.mask, start, 3.0, method="coverage", to_linear=srgb_to_linear, crop=True
    )
    np.testing.assert_array_equal(cropped, coverage)
    assert info_crop == info


def test_clipped_edges_fall_back_to_the_gradient():
    view = make_view(tilt=20, angle=0.3)
    image = srgb_view(view, material=1.5)  # the sample clips at 1
    start = view.corners + np.random.default_rng(2).normal(0, 0.5, (4, 2))
    corners, info = refine_corners(
        image, view.mask, start, 3.0, method="coverage", to_linear=srgb_to_linear
    )
    assert [e["estimator"] for e in info["edges"]] == ["gradient"] * 4
    np.testing.assert_array_equal(corners, refine_corners(image, view.mask, start, 3.0)[0])


def test_stage_refines_on_the_reference_frame(tmp_path):
    results = reference_frame_refinement(tmp_path, AnnealingFitter)
    # the eroded outline's bias: 0.17-0.23 px a corner (mean 0.20 from the annealed corners,
    # 0.196 from the free quadrilateral's), against the reference frame's 0.03 at most
    assert results["default"][0].mean() > 0.15, results["default"][0]
    assert results["reference"][0].max() < 0.06, results["reference"][0]
    assert results["reference"][1]["image"] == "reference frame, srgb decoded"
    assert results["reference"][1]["method"] == "coverage"
    assert results["default"][1]["image"] == "diffuse"


def test_reference_of_another_size_falls_back_to_the_diffuse_image(tmp_path):
    view = make_view(tilt=20, angle=0.3)
    small = make_view(tilt=20, angle=0.3, size=(160, 120), f=150.0)
    capture = write_view_capture(tmp_path / "cap", small)
    ctx = StageContext("fit", AnnealingFitter.defaults() | {"refine_image": "reference"}, seed=0)
    quad = AnnealingFitter().run(
        ctx, capture=capture, diffuse=Image(view.image), mask=Mask(view.mask)
    )["quad"]
    assert ctx.record["refine"]["image"] == "diffuse"
    assert any("reference frame is 160x120" in w for w in ctx.warnings)
    assert corner_distances(quad.corners, view.corners)[0].max() < 1.0
