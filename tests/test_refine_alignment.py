"""aligner.refine_ecc (and its helpers) on the small simulated studio capture, whose ground
truth holds every frame's exact homography."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.artifacts import Alignment, Scores, Selection
from difftex.capture import open_capture
from difftex.geometry import project_points
from difftex.plugins.align import ecc
from difftex.plugins.align.ecc import (
    EccRefiner,
    ecc_agreement,
    ecc_crop_boxes,
    refine_ecc_pyramid,
    residual_misalignment,
    sample_region,
)
from difftex.plugins.align.guided import (
    GuidedSiftMatcher,
    frame_homography_prior,
    prediction_disagreement,
)
from difftex.plugins.align.matcher import SiftMatcher
from difftex.plugins.composite.minimum import MinCompositor
from difftex.stage import StageContext


def material(capture, erode=7):
    mask = cv2.imread(str(capture.truth.root / "material_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    return cv2.erode(mask.astype(np.uint8), np.ones((erode, erode), np.uint8)).astype(bool)


#: a true homography pushed 1.5 px right and scaled 1 % about (160, 120)
NUDGE = np.array([[1.01, 0, 1.5 - 0.01 * 160], [0, 1.01, -0.01 * 120], [0, 0, 1.0]])


def ecc_image_sides(monkeypatch) -> list[int]:
    """The longest image side of every ``cv2.findTransformECCWithMask`` call from now on
    (the list fills as ECC runs)."""
    seen: list[int] = []
    real = ecc.cv2.findTransformECCWithMask

    def spy(template, image, *args):
        seen.append(max(template.shape + image.shape))
        return real(template, image, *args)

    monkeypatch.setattr(ecc.cv2, "findTransformECCWithMask", spy)
    return seen


def error_px(capture, i, H):
    """Mean distance (reference px) over the material between H and the true homography."""
    ys, xs = np.nonzero(material(capture))
    pts = np.column_stack([xs, ys])[::25].astype(np.float64)
    true = np.asarray(capture.truth.homographies[i], np.float64)
    frame_pts = project_points(np.linalg.inv(true), pts)
    return float(np.linalg.norm(project_points(H, frame_pts) - pts, axis=1).mean())


#: SIFT + RANSAC alone, as in the paper: no sub-pixel polish, features at 1024 px
PAPER_SIFT = {"polish": "none", "working_size": 1024}


@pytest.fixture(scope="module")
def polished(sim_capture):
    """The matcher's default: SIFT at 640 px polished by optical flow (plugins/align/polish.py)."""
    capture = open_capture(sim_capture)
    selection = Selection(indices=list(range(len(capture.frames))))
    return SiftMatcher().run(
        StageContext("align", SiftMatcher.defaults()), capture=capture, selection=selection
    )["alignment"]


@pytest.fixture(scope="module")
def aligned(sim_capture):
    capture = open_capture(sim_capture)
    selection = Selection(indices=list(range(len(capture.frames))))
    sift = SiftMatcher().run(
        StageContext("align", SiftMatcher.defaults() | PAPER_SIFT),
        capture=capture,
        selection=selection,
    )["alignment"]
    ctx = StageContext("refine", EccRefiner.defaults())
    refined = EccRefiner().run(ctx, capture=capture, alignment=sift)["alignment"]
    return capture, sift, refined, ctx.record


def test_ecc_reaches_sub_pixel(aligned):
    """SIFT + RANSAC homographies are 0.2-1.5 px off on average over the sample (up to 3 px at
    its corners); after pyramid ECC on the sample every kept frame is within 0.15 px."""
    capture, sift, refined, record = aligned
    before = {i: error_px(capture, i, sift.homographies[i]) for i in sift.aligned if i}
    after = {i: error_px(capture, i, refined.homographies[i]) for i in refined.aligned if i}
    assert len(after) >= 0.8 * len(before) >= 6
    assert max(before.values()) > 0.6
    assert max(after.values()) < 0.15, after
    assert np.mean(list(after.values())) < 0.35 * np.mean(list(before.values()))
    assert record["region"].startswith("sample")


def test_residual_reported_per_frame(aligned):
    capture, _, refined, record = aligned
    for i in refined.aligned:
        if i == capture.reference:
            continue
        info = refined.info[i]
        assert info["refined"] is True
        assert 0 <= info["residual_px"] < 0.5
        assert info["residual_cells"] >= 4
        assert 0.5 < info["ecc_correlation"] <= 1.0
    assert set(record["residual_px"]) == {str(i) for i in refined.aligned if i}


def test_flow_polish_reaches_sub_pixel(aligned, polished):
    """The matcher's default polish (Lucas-Kanade tracks into the warped frame, over the whole
    frame) brings SIFT + RANSAC within 0.4 px on every frame of this small capture, 0.13 px on
    average (measured: 0.03-0.32); ECC on the sample alone does better still (0.15 px max)."""
    capture, sift, _, _ = aligned
    before = {i: error_px(capture, i, sift.homographies[i]) for i in sift.aligned if i}
    after = {i: error_px(capture, i, polished.homographies[i]) for i in polished.aligned if i}
    assert len(after) >= 0.8 * len(before) >= 6
    assert all(polished.info[i]["polished"] for i in after)
    assert all(polished.info[i]["flow_inliers"] >= 30 for i in after)
    assert max(after.values()) < 0.4, after
    assert np.mean(list(after.values())) < 0.2, after
    assert np.mean(list(after.values())) < 0.5 * np.mean(list(before.values()))


def test_seams_from_misalignment(aligned, polished):
    """The paper's minimum over every aligned frame: SIFT's sub-pixel errors leave dark seams
    along the tile edges (measured MSE ~15), the refined homographies do not (~4.7), nor do the
    flow-polished ones."""
    capture, sift, refined, _ = aligned
    truth = capture.truth.load("diffuse_reference")
    mask = material(capture)

    def composite_mse(alignment):
        kept = alignment.aligned
        scores = Scores(ncc={i: 1.0 for i in kept}, kept=kept)
        out = (
            MinCompositor()
            .run(StageContext("c", {}), capture=capture, alignment=alignment, scores=scores)[
                "diffuse"
            ]
            .pixels
        )
        err = np.rint(out * 255) - np.rint(truth * 255)
        return float(np.mean(err[mask] ** 2))

    common = sorted(set(sift.aligned) & set(refined.aligned) & set(polished.aligned))
    only = lambda a: Alignment({i: a.homographies[i] for i in common})  # noqa: E731
    mse_sift, mse_refined = composite_mse(only(sift)), composite_mse(only(refined))
    mse_polished = composite_mse(only(polished))
    print(f"composite MSE: sift {mse_sift:.2f}, ecc {mse_refined:.2f}, flow {mse_polished:.2f}")
    assert mse_refined < 0.5 * mse_sift, (mse_refined, mse_sift)
    assert mse_polished < 0.5 * mse_sift, (mse_polished, mse_sift)


def test_perturbed_homography_recovered(sim_capture):
    """A true homography pushed 1.5 px right and scaled 1 % comes back within 0.1 px; the
    residual measurement sees the error before and not after."""
    capture = open_capture(sim_capture)
    reference = capture.load(0)
    region, _ = sample_region(reference)
    i = 4
    true = np.asarray(capture.truth.homographies[i], np.float64)
    nudge = NUDGE
    frame = capture.load(i)
    before = residual_misalignment(frame, reference, nudge @ true, region)
    H, corr = refine_ecc_pyramid(frame, reference, nudge @ true, region)
    after = residual_misalignment(frame, reference, H, region)
    assert error_px(capture, i, nudge @ true) > 1.4
    assert error_px(capture, i, H) < 0.1
    assert before["residual_px"] > 1.0
    assert after["residual_px"] < 0.3
    assert corr > 0.8


def test_ecc_on_the_region_s_box_is_ecc_on_the_whole_images(sim_capture, monkeypatch):
    """ECC on the sample's bounding box (and the part of the frame that maps onto it) lands
    where ECC on the whole images does, within 0.002 px, with the same correlation. (This
    capture is small: the margin is narrowed and any saving taken, so that a box is cut.)"""
    monkeypatch.setattr(ecc, "CROP_MARGIN_SD", 2.0)
    monkeypatch.setattr(ecc, "CROP_MAX_AREA", 1.0)
    capture = open_capture(sim_capture)
    reference = capture.load(0)
    region, _ = sample_region(reference)
    nudge = NUDGE
    corners = np.array([[20.0, 20], [300, 20], [300, 220], [20, 220]])
    results = {}
    for i in (2, 4):
        H0 = nudge @ np.asarray(capture.truth.homographies[i], np.float64)
        frame = capture.load(i)
        boxes = ecc_crop_boxes(region, H0, (capture.width, capture.height), 4, 3.0)
        assert boxes is not None, "the sample's box is the point of this test"
        (x0, y0, x1, y1), _ = boxes
        assert x0 % 4 == 0 and y0 % 4 == 0 and (x1 - x0) * (y1 - y0) < reference[..., 0].size
        ys, xs = np.nonzero(region)
        assert x0 <= xs.min() and xs.max() < x1 and y0 <= ys.min() and ys.max() < y1
        results[i] = refine_ecc_pyramid(frame, reference, H0, region)
    monkeypatch.setattr(ecc, "ecc_crop_boxes", lambda *args, **kwargs: None)
    for i, (H_box, corr_box) in results.items():
        H0 = nudge @ np.asarray(capture.truth.homographies[i], np.float64)
        H_whole, corr_whole = refine_ecc_pyramid(capture.load(i), reference, H0, region)
        moved = project_points(H_box, corners) - project_points(H_whole, corners)
        assert np.abs(moved).max() < 0.002
        assert abs(corr_box - corr_whole) < 1e-4
        assert error_px(capture, i, H_box) < 0.1


def test_the_guard_s_agreement_and_the_residual_on_the_region_s_box_are_the_whole_images(
    sim_capture, monkeypatch
):
    """ecc_agreement and residual_misalignment over a region read only its box (and the part
    of the frame that maps onto it): the same figures as on the whole images, for a right and
    a 0.7 px nudged homography. (This capture is small: any saving is taken, so that a box is
    cut.)"""
    monkeypatch.setattr(ecc, "CROP_MAX_AREA", 1.0)
    capture = open_capture(sim_capture)
    reference = capture.load_grey(0)
    region, _ = sample_region(capture.load(0))
    nudge = np.array([[1, 0, 0.7], [0, 1, -0.3], [0, 0, 1.0]])
    cut = []
    real_crop = ecc.crop_to_region

    def spy(frame, ref, *args):
        out = real_crop(frame, ref, *args)
        cut.append(out[1].size < ref.size)
        return out

    figures = {}
    for crop in (True, False):
        monkeypatch.setattr(
            ecc, "crop_to_region", spy if crop else lambda f, r, reg, hs, sd: (f, r, reg, hs)
        )
        for i in (2, 4):
            true = np.asarray(capture.truth.homographies[i], np.float64)
            frame = capture.load_grey(i)
            figures[crop, i] = (
                ecc_agreement(frame, reference, [true, nudge @ true], region),
                residual_misalignment(frame, reference, nudge @ true, region),
            )
    assert cut and all(cut), "the sample's box is the point of this test"
    for i in (2, 4):
        (agree_box, residual_box), (agree_whole, residual_whole) = (
            figures[True, i],
            figures[False, i],
        )
        np.testing.assert_allclose(agree_box, agree_whole, atol=1e-4)
        assert agree_box[0] > agree_box[1]  # the nudge lowers the agreement
        assert residual_box["residual_cells"] == residual_whole["residual_cells"] > 0
        assert abs(residual_box["residual_px"] - residual_whole["residual_px"]) < 0.01
        assert 0.5 < residual_box["residual_px"] < 1.0  # the 0.76 px nudge is seen


def test_residual_measures_a_known_shift(sim_capture):
    capture = open_capture(sim_capture)
    reference = capture.load(0)
    region, _ = sample_region(reference)
    true = np.asarray(capture.truth.homographies[3], np.float64)
    shift = np.array([[1, 0, 0.0], [0, 1, 0.6], [0, 0, 1.0]])
    measured = residual_misalignment(capture.load(3), reference, shift @ true, region)
    assert abs(measured["residual_px"] - 0.6) < 0.2


def test_a_frame_that_cannot_be_refined_is_dropped(sim_capture):
    """Unguarded (guard: false), a homography 40 px off: ECC either fails or lands elsewhere;
    the frame is dropped with the reason, its homography kept."""
    capture = open_capture(sim_capture)
    true = {i: np.asarray(H, np.float64) for i, H in enumerate(capture.truth.homographies)}
    wrong = np.array([[1, 0, 40.0], [0, 1, 25.0], [0, 0, 1.0]]) @ true[2]
    alignment = Alignment({0: np.eye(3), 2: wrong, 3: true[3]})
    out = EccRefiner().run(
        StageContext("refine", EccRefiner.defaults() | {"guard": False}),
        capture=capture,
        alignment=alignment,
    )["alignment"]
    assert 2 in out.dropped and ("ECC" in out.dropped[2] or "residual" in out.dropped[2])
    assert 2 in out.homographies
    assert 3 in out.aligned and error_px(capture, 3, out.homographies[3]) < 0.15


def test_a_refinement_that_goes_elsewhere_is_rejected_not_dropped(sim_capture):
    """Guarded (the default), the same homography 40 px off keeps its place: the frame is not
    dropped by the refinement (the scorer judges it), the refinement is rejected with its
    reason; the good frame is still refined to within 0.15 px."""
    capture = open_capture(sim_capture)
    true = {i: np.asarray(H, np.float64) for i, H in enumerate(capture.truth.homographies)}
    wrong = np.array([[1, 0, 40.0], [0, 1, 25.0], [0, 0, 1.0]]) @ true[2]
    alignment = Alignment({0: np.eye(3), 2: wrong, 3: true[3]})
    ctx = StageContext("refine", EccRefiner.defaults())
    out = EccRefiner().run(ctx, capture=capture, alignment=alignment)["alignment"]
    assert 2 in out.aligned
    assert out.info[2]["refine_status"].startswith("rejected: ")
    assert ctx.record["rejected"] == {"2": out.info[2]["refine_status"]}
    np.testing.assert_array_equal(out.homographies[2], wrong)
    assert 3 in out.aligned and error_px(capture, 3, out.homographies[3]) < 0.15
    assert out.info[3]["refine_status"] == "accepted"


def test_orientation_prior_predicts_up_to_a_similarity(sim_capture):
    """From the IMU orientations alone the homography is known up to scale and shift: the
    true ones agree with the prediction within a few percent of the image diagonal (measured
    2-31 px of 400, the worst at 42 degrees elevation), a homography turned by 15 degrees in
    perspective does not."""
    capture = open_capture(sim_capture)
    K = capture.intrinsics().matrix()
    q0 = capture.frames[0].orientation
    disagreements = []
    for i in range(1, len(capture.frames)):
        prior = frame_homography_prior(K, capture.frames[i].orientation, q0)
        disagreements.append(
            prediction_disagreement(
                np.asarray(capture.truth.homographies[i]), prior, capture.width, capture.height
            )
        )
    assert np.median(disagreements) < 0.03 * 400
    true = np.asarray(capture.truth.homographies[4])
    prior = frame_homography_prior(K, capture.frames[4].orientation, q0)
    tilt = np.array([[1, 0, 0], [0, 1, 0], [0.0015, 0.0, 1.0]])
    assert prediction_disagreement(tilt @ true, prior, capture.width, capture.height) > 3 * max(
        disagreements[3], 5.0
    )


def test_guided_matcher_on_a_repetitive_checker(sim_capture_factory):
    """On a 2 cm checker most SIFT + RANSAC fits fail (ambiguous descriptors) or are off; the
    guided matcher adds the prior-plus-correlation candidates, and after ECC more frames are
    within half a pixel than with SIFT alone."""
    capture = open_capture(
        sim_capture_factory(
            "studio", sets={"material.albedo.generator": "checker", "material.albedo.scale_m": 0.02}
        )
    )
    selection = Selection(indices=list(range(len(capture.frames))))

    def good_frames(matcher):
        ctx = StageContext("align", matcher.defaults())
        alignment = matcher().run(ctx, capture=capture, selection=selection)["alignment"]
        refined = EccRefiner().run(
            StageContext("refine", EccRefiner.defaults()), capture=capture, alignment=alignment
        )["alignment"]
        return [
            i for i in refined.aligned if i and error_px(capture, i, refined.homographies[i]) < 0.5
        ], ctx.record

    sift_good, _ = good_frames(SiftMatcher)
    guided_good, record = good_frames(GuidedSiftMatcher)
    assert len(guided_good) >= len(sift_good) + 2, (sift_good, guided_good)
    assert any(v == "prior" for v in record["guided"].values())


def test_ecc_on_a_large_frame_stops_a_level_above_full_resolution(sim_capture, monkeypatch):
    """Above ECC_MAX_SIDE the pyramid's finest level is a halving: the refinement still lands
    within 0.1 px of the truth (at full resolution) from a 1.5 px nudge, and the ECC calls
    see no image larger than the limit. (This capture is small: the limit is lowered.)"""
    capture = open_capture(sim_capture)
    limit = max(capture.width, capture.height) // 2 + 8
    monkeypatch.setattr(ecc, "ECC_MAX_SIDE", limit)
    assert ecc.finest_level(capture.width, capture.height) == 1
    assert ecc.finest_level(limit, limit) == 0
    seen = ecc_image_sides(monkeypatch)
    reference = capture.load(0)
    region, _ = sample_region(reference)
    nudge = NUDGE
    for i in (2, 4):
        H0 = nudge @ np.asarray(capture.truth.homographies[i], np.float64)
        assert error_px(capture, i, H0) > 1.0
        H, corr = refine_ecc_pyramid(capture.load(i), reference, H0, region)
        assert error_px(capture, i, H) < 0.1 and corr > 0.8
    assert seen and max(seen) <= limit


def test_guided_checks_stop_at_their_max_side_with_the_same_coarse_levels():
    """matcher.guided's guide_ecc_max_side drops the pyramid's finest levels and keeps the
    coarse ones ECC would start from (never fewer than one); null keeps the whole pyramid."""
    from difftex.plugins.align.guided import CHECK_LEVELS, check_pyramid

    assert check_pyramid(960, 720, None) == (CHECK_LEVELS, None)
    assert check_pyramid(960, 720, 2048) == (CHECK_LEVELS, 2048)  # no level above it
    assert check_pyramid(960, 720, 640) == (CHECK_LEVELS - 1, 640)  # stops at 480 px
    assert check_pyramid(960, 720, 300) == (CHECK_LEVELS - 2, 300)  # 240 px
    assert check_pyramid(960, 720, 64) == (1, 64)
    # a 5 MP frame: ECC's own finest level is already a halving (1296 px); 640 px is 2 more
    assert check_pyramid(2592, 1944, 640) == (1, 640)
    assert check_pyramid(2592, 1944, 1400) == (CHECK_LEVELS, 1400)


def test_guided_check_with_a_max_side_refines_below_it_and_lands_within_a_pixel(
    sim_capture, monkeypatch
):
    """The guided check's ECC with guide_ecc_max_side sees no image larger than it and still
    brings a 1.5 px nudge of the true homography within 0.25 px (half-resolution ECC), the
    candidate's decision unchanged."""
    from difftex.plugins.align import guided

    capture = open_capture(sim_capture)
    limit = max(capture.width, capture.height) // 2 + 8
    seen = ecc_image_sides(monkeypatch)
    reference = capture.load_grey(0)
    nudge = NUDGE
    i = 4
    H0 = nudge @ np.asarray(capture.truth.homographies[i], np.float64)
    best = guided.best_candidate(
        capture.load_grey(i),
        reference,
        {"sift": H0},
        capture.width,
        capture.height,
        max_side=limit,
    )
    assert best is not None and best[0] == "sift"
    assert error_px(capture, i, H0) > 1.0
    assert error_px(capture, i, best[1]) < 0.25
    assert seen and max(seen) <= limit


def test_the_reference_is_segmented_once_per_content(sim_capture, monkeypatch):
    """The refinement and the compositor both find the sample in the reference: the second
    ask (a new array, the same pixels) reuses the first's segmentation; other pixels are
    segmented anew; each caller gets its own copy."""
    calls = []
    real = ecc.segment_floodfill

    def counting(image, *args, **kwargs):
        calls.append(image.shape)
        return real(image, *args, **kwargs)

    monkeypatch.setattr(ecc, "segment_floodfill", counting)
    monkeypatch.setattr(ecc, "_SEGMENTATIONS", type(ecc._SEGMENTATIONS)())
    capture = open_capture(sim_capture)
    first, how = sample_region(capture.load(0), 0)
    again, _ = sample_region(capture.load(0).copy(), 8)
    assert len(calls) == 1 and how.startswith("sample")
    assert again.sum() > first.sum()  # the margin is applied to the kept mask
    expected = first.copy()
    first[:] = False  # a caller's copy: the kept mask is untouched
    assert np.array_equal(sample_region(capture.load(0), 0)[0], expected)
    assert np.array_equal(expected, real(capture.load(0)).mask)
    assert len(calls) == 1
    other = capture.load(0)
    other[:20] = 0.0
    sample_region(other, 0)
    assert len(calls) == 2
