"""The matchers recover known homographies to well under a pixel and drop what they cannot align."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Selection
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import (
    corner_distances,
    homography_corner_error,
    homography_defect,
    project_points,
    resize_transform,
    scale_homography,
)
from difftex.plugins.align.features import Features, find_features, guided_matches, working_grey
from difftex.plugins.align.matcher import AkazeMatcher, OrbMatcher, SiftMatcher, match_pair
from difftex.stage import StageContext

W, H = 640, 480
MATCHERS = {"sift": SiftMatcher, "orb": OrbMatcher, "akaze": AkazeMatcher}


def canvas(size=(900, 700), seed=1) -> np.ndarray:
    """A procedural material: multi-scale noise plus random ellipses (BGR float in [0, 1])."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w, 3), np.float32)
    for sigma, amp in ((2, 0.6), (5, 0.8), (14, 1.0)):
        noise = rng.random((h, w, 1)).astype(np.float32)
        img += amp * (cv2.GaussianBlur(noise, (0, 0), sigma)[..., None] - 0.5) * sigma**0.5
    for _ in range(700):
        shade = float(rng.uniform(-0.4, 0.4))
        colour = tuple(shade + float(c) for c in rng.uniform(-0.1, 0.1, 3))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(2, 16)), int(rng.integers(2, 16)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
    return np.clip(0.5 + img, 0, 1)


def view(tex: np.ndarray, A: np.ndarray) -> np.ndarray:
    """The image of ``tex`` under ``A`` (canvas pixels -> image pixels), W x H."""
    return cv2.warpPerspective(
        tex, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )


def add_noise_and_highlight(img, seed, centre=(420, 200), radius=60):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:H, :W]
    blob = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * radius**2))
    out = img + 0.9 * blob[..., None].astype(np.float32) + rng.normal(0, 0.01, img.shape)
    return np.clip(out, 0, 1).astype(np.float32)


A_REF = np.array([[1.0, 0, -120], [0, 1.0, -100], [0, 0, 1]])
A_FRAMES = {
    1: np.array([[0.97, 0.06, -110], [-0.05, 1.01, -80], [4e-5, -2e-5, 1]]),
    2: np.array([[1.08, -0.03, -170], [0.02, 0.92, -95], [-3e-5, 6e-5, 1]]),
}


def truth(i):
    """Frame i pixels -> reference pixels."""
    return A_REF @ np.linalg.inv(A_FRAMES[i])


def write_capture(root: Path, images: list, reference: int = 0, orientations=None) -> Path:
    """A capture directory (DESIGN.md section 2): 8-bit PNG frames and capture.yaml."""
    (root / "frames").mkdir(parents=True, exist_ok=True)
    frames = []
    for k, img in enumerate(images):
        name = f"frames/{k:04d}.png"
        cv2.imwrite(str(root / name), np.clip(np.rint(img * 255), 0, 255).astype(np.uint8))
        entry = {"image": name, "time": 0.1 * k}
        if orientations is not None and orientations[k] is not None:
            entry["orientation"] = [float(v) for v in orientations[k]]
        frames.append(entry)
    doc = {"difftex_capture": 1, "reference": reference, "frames": frames}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Reference, two warped frames with noise and a highlight, and a flat grey frame."""
    tex = canvas()
    ref = add_noise_and_highlight(view(tex, A_REF), 0, centre=(300, 260))
    frames = [add_noise_and_highlight(view(tex, A_FRAMES[i]), i) for i in (1, 2)]
    grey = np.full((H, W, 3), 0.5, np.float32)
    root = write_capture(tmp_path_factory.mktemp("synthetic"), [ref, *frames, grey])
    return open_capture(root)


def run_matcher(cls, capture, indices=None, seed=0, debug=None, **params):
    ctx = StageContext(
        stage_id="align", params=cls.defaults() | params, seed=seed, debug_writer=debug
    )
    sel = Selection(list(range(len(capture.frames))) if indices is None else indices)
    return cls().run(ctx, capture=capture, selection=sel)["alignment"], ctx


@pytest.mark.parametrize("method", sorted(MATCHERS))
def test_matcher_recovers_homography_within_a_pixel(synthetic, method):
    alignment, ctx = run_matcher(MATCHERS[method], synthetic)
    assert np.array_equal(alignment.homographies[0], np.eye(3))
    for i in (1, 2):
        assert i not in alignment.dropped, alignment.dropped
        err = homography_corner_error(alignment.homographies[i], truth(i), W, H)
        assert err < 1.0, f"{method} frame {i}: corner error {err:.3f} px"
        assert alignment.info[i]["n_inliers"] >= 15
        assert alignment.info[i]["n_inliers"] <= alignment.info[i].get(
            "n_guided_matches", alignment.info[i]["n_matches"]
        )
    assert alignment.aligned == [0, 1, 2]
    assert ctx.record["aligned"] == 3
    json.dumps(alignment.to_state()[0])
    json.dumps(ctx.record)


@pytest.mark.parametrize("method", sorted(MATCHERS))
def test_flat_grey_frame_is_dropped_for_too_few_features(synthetic, method):
    alignment, _ = run_matcher(MATCHERS[method], synthetic, indices=[0, 1, 3])
    assert alignment.dropped[3].startswith("too few features")
    assert 3 not in alignment.homographies
    assert alignment.info[3]["n_features"] < 15


def test_working_resolution_homography_is_scaled_back_to_full_resolution(synthetic):
    alignment, ctx = run_matcher(SiftMatcher, synthetic, indices=[0, 1], working_size=400)
    assert ctx.record["working_size"] == [400, 300]
    assert homography_corner_error(alignment.homographies[1], truth(1), W, H) < 1.5


@pytest.mark.parametrize("estimator", ["usac_magsac", "usac_accurate", "usac_prosac"])
def test_usac_estimators_agree_with_truth(synthetic, estimator):
    alignment, _ = run_matcher(SiftMatcher, synthetic, indices=[0, 2], estimator=estimator)
    assert homography_corner_error(alignment.homographies[2], truth(2), W, H) < 1.0


def test_matching_is_deterministic_and_order_independent(synthetic):
    a, _ = run_matcher(SiftMatcher, synthetic, indices=[0, 1, 2], estimator="ransac")
    b, _ = run_matcher(SiftMatcher, synthetic, indices=[0, 2])
    c, _ = run_matcher(SiftMatcher, synthetic, indices=[0, 1, 2])
    assert np.array_equal(a.homographies[2], b.homographies[2])
    assert np.array_equal(a.homographies[1], c.homographies[1])
    assert a.info == c.info


def test_too_few_inliers_drops_frame_but_keeps_its_homography(tmp_path):
    """Quadrants swapped: every quadrant matches, but no single homography explains more than
    about a quarter of the matches."""
    ref = view(canvas(), A_REF)
    swapped = np.roll(ref, (H // 2, W // 2), axis=(0, 1))
    good = view(canvas(), A_FRAMES[1])
    capture = open_capture(write_capture(tmp_path, [ref, swapped, good]))
    loose, _ = run_matcher(SiftMatcher, capture)
    info = loose.info[1]
    assert info["n_matches"] > 100 and info["n_inliers"] < 0.4 * info["n_matches"]
    # without guided matching, which would find the rest of that quadrant's support
    strict, _ = run_matcher(SiftMatcher, capture, min_inliers=info["n_inliers"] + 1, rematch=False)
    assert strict.dropped[1].startswith(f"too few inliers: {info['n_inliers']} of")
    assert 1 in strict.homographies and strict.aligned == [0, 2]


def test_no_frame_aligned_is_a_stage_error_naming_what_to_relax(tmp_path):
    ref = view(canvas(), A_REF)
    grey = np.full_like(ref, 0.5)
    capture = open_capture(write_capture(tmp_path, [ref, grey, grey]))
    with pytest.raises(StageError) as info:
        run_matcher(SiftMatcher, capture)
    message = str(info.value)
    assert "none of the 2 selected frames could be aligned" in message
    assert "too few features" in message and "align.min_inliers" in message


def test_debug_picture_shows_matches_of_a_representative_frame(synthetic):
    pictures = {}
    _, ctx = run_matcher(
        SiftMatcher, synthetic, debug=lambda name, img: pictures.update({name: img})
    )
    assert list(pictures) == ["align-matches"]
    picture = pictures["align-matches"]
    assert picture.dtype == np.uint8 and picture.shape[1] == 2 * W
    assert ctx.record["debug_frame"] in (1, 2)


def test_flat_reference_is_a_stage_error(tmp_path):
    grey = np.full((120, 160, 3), 0.4, np.float32)
    capture = open_capture(write_capture(tmp_path, [grey, grey]))
    with pytest.raises(StageError, match="reference frame has only"):
        run_matcher(SiftMatcher, capture)


def test_unreadable_frame_is_dropped_with_its_reason(synthetic, tmp_path):
    tex = canvas()
    root = write_capture(
        tmp_path, [view(tex, A_REF), view(tex, A_FRAMES[1]), view(tex, A_FRAMES[2])]
    )
    data = (root / "frames/0001.png").read_bytes()
    (root / "frames/0001.png").write_bytes(data[: len(data) // 2])
    alignment, _ = run_matcher(SiftMatcher, open_capture(root))
    assert alignment.dropped[1].startswith("cannot load frame: truncated PNG")


def test_match_pair_on_a_real_texture_if_present():
    path = Path("/work/shared/data/textures/floor_long_white_tiles_diff_1k.jpg")
    if not path.exists():
        pytest.skip("shared textures not present")
    tex = cv2.imread(str(path)).astype(np.float32) / 255
    ref = view(tex, A_REF)
    frame = add_noise_and_highlight(view(tex, A_FRAMES[2]), 5)
    result = match_pair(frame, ref, "sift")
    assert result.reason is None
    assert homography_corner_error(result.H, truth(2), W, H) < 1.0


def plane_view(tilt_deg: float, azimuth_deg: float, dist=0.5, size_m=0.3, tex_px=900):
    """Homography texture pixels -> image pixels of a pinhole camera (f = 500 px) looking at the
    texture, laid on the plane z = 0, from ``tilt_deg`` off its normal."""
    K = np.array([[500, 0, (W - 1) / 2], [0, 500, (H - 1) / 2], [0, 0, 1.0]])
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    centre = dist * np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = -np.cross(right, forward)
    R = np.stack([right, down, forward])
    S = np.array([[size_m / tex_px, 0, -size_m / 2], [0, -size_m / tex_px, size_m / 2], [0, 0, 1]])
    return K @ np.column_stack([R[:, 0], R[:, 1], -R @ centre]) @ S


def test_steep_view_that_sees_past_the_horizon_is_aligned_not_dropped():
    tex = canvas(size=(900, 900))
    top, steep = plane_view(0, 0), plane_view(55, 200)
    ref = cv2.warpPerspective(tex, top, (W, H), borderValue=(0.4, 0.4, 0.4))
    frame = cv2.warpPerspective(tex, steep, (W, H), borderValue=(0.4, 0.4, 0.4))
    true_H = top @ np.linalg.inv(steep)
    assert "horizon" in homography_defect(true_H, W, H)  # a frame corner sees the sky
    result = match_pair(frame, ref, "sift")
    assert result.reason is None
    sample = np.array([[0, 0], [899, 0], [899, 899], [0, 899]], float)
    errors = np.linalg.norm(
        project_points(result.H, project_points(steep, sample)) - project_points(top, sample),
        axis=1,
    )
    assert errors.max() < 1.5


# -- geometry helpers the matcher relies on ------------------------------------------------------


def test_resize_transform_follows_opencv_pixel_centres():
    img = np.zeros((300, 400), np.float32)
    img[150:154, 201:205] = 1.0  # a 4x4 square centred at (202.5, 151.5)
    small = cv2.resize(img, (100, 75), interpolation=cv2.INTER_AREA)
    ys, xs = np.mgrid[:75, :100]
    centroid = np.array([(xs * small).sum(), (ys * small).sum()]) / small.sum()
    T = resize_transform((400, 300), (100, 75))
    expected = (T @ [202.5, 151.5, 1.0])[:2]
    assert np.allclose(centroid, expected, atol=0.02)
    grey, to_work = working_grey(np.zeros((300, 400, 3), np.float32), 100)
    assert grey.shape == (75, 100) and np.allclose(to_work, T)


def test_homography_defects_are_named():
    assert homography_defect(np.eye(3), W, H) is None
    assert homography_defect(np.full((3, 3), np.nan), W, H) == "non-finite homography"
    assert homography_defect(np.diag([1.0, 1.0, 0.0]), W, H) == "near-singular homography"
    assert "flips orientation" in homography_defect(np.diag([-1.0, 1.0, 1.0]), W, H)
    assert "absurd scale" in homography_defect(np.diag([20.0, 20.0, 1.0]), W, H)
    assert "absurd scale" in homography_defect(np.diag([0.05, 0.05, 1.0]), W, H)
    horizon = np.array([[1, 0, 0], [0, 1, 0], [-2.0 / W, 0, 1.0]])
    assert "horizon" in homography_defect(horizon, W, H)
    # a steep view may see above the plane's horizon: fine if the support is on the plane side
    support = np.array([[10.0, 10], [200, 50], [100, 400], [250, 300]])
    steep = np.array([[1, 0, 0], [0, 1, 0], [-1.5 / W, 0, 1.0]])  # horizon at x = 427
    assert "horizon" in homography_defect(steep, W, H)
    assert homography_defect(steep, W, H, points=support) is None
    assert "both sides" in homography_defect(steep, W, H, points=np.r_[support, [[600, 10]]])
    assert "flips" in homography_defect(-np.diag([-1.0, 1.0, 1.0]), W, H, points=support)


def test_scale_homography_expresses_a_working_homography_at_full_resolution():
    full = np.array([[1.02, 0.03, 12.0], [-0.01, 0.98, -7.0], [1e-5, 2e-5, 1.0]])
    to_work = resize_transform((W, H), (W // 4, H // 4))
    work = to_work @ full @ np.linalg.inv(to_work)
    assert homography_corner_error(scale_homography(work, to_work, to_work), full, W, H) < 1e-9


def test_corner_distances_measure_a_shift():
    shift = np.array([[1, 0, 3.0], [0, 1, -4.0], [0, 0, 1]])
    assert np.allclose(corner_distances(shift, np.eye(3), W, H), 5.0)


@pytest.mark.parametrize("method", sorted(MATCHERS))
def test_threads_do_not_change_the_result(synthetic, method):
    one, _ = run_matcher(MATCHERS[method], synthetic, threads=1)
    two, _ = run_matcher(MATCHERS[method], synthetic, threads=3)
    assert one.dropped == two.dropped
    assert sorted(one.homographies) == sorted(two.homographies)
    for i in one.homographies:
        assert np.array_equal(one.homographies[i], two.homographies[i])


def repeated_tiles(size=(900, 700), period=60, marks=3, seed=3) -> np.ndarray:
    """One motif repeated on a grid (grout lines, a dot, a stroke) with a few unique dark marks:
    every grid feature has look-alikes one period away, so the global ratio test keeps only the
    handful of matches on the marks (BGR float in [0, 1])."""
    rng = np.random.default_rng(seed)
    motif = np.full((period, period), 0.55, np.float32)
    cv2.rectangle(motif, (0, 0), (period - 1, 5), 0.9, -1)
    cv2.rectangle(motif, (0, 0), (5, period - 1), 0.9, -1)
    cv2.circle(motif, (period // 2, period // 2), 9, 0.25, -1)
    cv2.line(motif, (15, 40), (45, 22), 0.8, 3)
    w, h = size
    img = np.tile(motif, (h // period + 1, w // period + 1))[:h, :w].copy()
    for _ in range(marks):
        centre = (int(rng.integers(100, w - 100)), int(rng.integers(100, h - 100)))
        axes = (int(rng.integers(6, 14)), int(rng.integers(3, 8)))
        cv2.ellipse(
            img, centre, axes, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(0, 0.2)), -1
        )
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.repeat(img[..., None], 3, axis=2)


def test_guided_rematching_aligns_a_repetitive_frame_the_ratio_test_alone_drops():
    tex = repeated_tiles()
    ref, frame = view(tex, A_REF), view(tex, A_FRAMES[2])
    old = match_pair(frame, ref, "sift", rematch=False)
    assert old.reason is not None and old.reason.startswith("too few matches"), old.reason
    assert old.info["n_matches"] < 15
    new = match_pair(frame, ref, "sift")
    assert new.reason is None, new.reason
    assert new.info["n_inliers"] > 10 * old.info["n_matches"]
    assert homography_corner_error(new.H, truth(2), W, H) < 1.0


def test_guided_rematching_does_not_grow_a_wrong_homography():
    """A first homography from a few chance matches between unrelated textures predicts
    unrelated places: the guided matches do not agree on it and the frame stays dropped, even
    when guided matching may start from 4 inliers."""
    unrelated = view(canvas(seed=5), A_FRAMES[1])
    result = match_pair(unrelated, view(canvas(), A_REF), "sift", rematch_from=4)
    assert result.reason is not None and result.reason.startswith("too few inliers")
    assert result.info["n_inliers"] < 15


def test_guided_matches_follow_the_homography_they_are_given():
    """Near the true homography nearly every feature finds its partner; 25 px off, with a 10 px
    search radius, almost nothing passes the neighbourhood ratio test and distance limit."""
    tex = canvas()
    p = SiftMatcher.defaults()
    detector = SiftMatcher().make_detector(p)
    ref, _, _ = find_features(detector, view(tex, A_REF), None, "none", None)
    frame, _, _ = find_features(detector, view(tex, A_FRAMES[1]), None, "none", None)
    assert isinstance(ref, Features) and len(ref) > 200
    right = guided_matches(frame, ref, truth(1), 10.0, 0.75, max_distance=200.0)
    shift = np.array([[1, 0, 25.0], [0, 1, 0], [0, 0, 1]])
    wrong = guided_matches(frame, ref, shift @ truth(1), 10.0, 0.75, max_distance=200.0)
    residual = np.linalg.norm(
        project_points(truth(1), frame.points[right[:, 0].astype(int)])
        - ref.points[right[:, 1].astype(int)],
        axis=1,
    )
    assert len(right) > 0.4 * min(len(frame), len(ref))
    assert np.mean(residual < 1.0) > 0.95
    assert len(wrong) < 0.05 * len(right)
    assert len(np.unique(right[:, 1])) == len(right)  # one match per reference feature


def test_pairs_within_is_every_pair_at_most_the_radius_apart():
    """The guided re-match's neighbour search (a grid of radius-sized cells) against all pairs,
    with points on the cells' borders and queries outside the points' extent."""
    from difftex.plugins.align.features import pairs_within

    rng = np.random.default_rng(7)
    for trial in range(60):
        query = rng.uniform(-40, 700, (int(rng.integers(0, 120)), 2))
        points = rng.uniform(0, 640, (int(rng.integers(1, 150)), 2))
        radius = float(rng.uniform(0.5, 40))
        if trial % 3 == 0:  # on a lattice: distances equal to the radius, points on cell borders
            radius = 10.0
            query, points = np.round(query / 5) * 5, np.round(points / 5) * 5
        rows, cols = pairs_within(query, points, radius)
        gap = query[:, None, :] - points[None, :, :]
        expected = np.argwhere(np.einsum("qpi,qpi->qp", gap, gap) <= radius * radius)
        np.testing.assert_array_equal(np.column_stack([rows, cols]).reshape(-1, 2), expected)
    assert [len(a) for a in pairs_within(np.zeros((0, 2)), points, 5.0)] == [0, 0]
