"""Flood-fill segmenter on synthetic images: a textured, perspective-distorted sample on a
plain or wood-grain table, rendered with anti-aliased edges (4x supersampling)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Image
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.plugins.segment.background import (
    border_pixels,
    fit_background,
    mahalanobis,
    masked_mean_cov,
    refine_edges,
    to_lab,
)
from difftex.plugins.segment.floodfill import FloodfillSegmenter, mask_overlay, segment_floodfill
from difftex.stage import StageContext

W, H = 400, 300
SS = 4  # supersampling factor


def plain_table(rng, shape) -> np.ndarray:
    """Grey-beige table with a soft vignette and noise."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xs - w / 2) / w) ** 2 + ((ys - h / 2) / h) ** 2
    shade = 1.0 - 0.25 * r2
    base = np.array([0.55, 0.60, 0.64], np.float32)
    return base * shade[..., None]


def lamp_table(rng, shape) -> np.ndarray:
    """A table lit by a lamp above the middle: the table next to the sample is brighter than
    anywhere on the image border."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = (xs - 0.5 * w) ** 2 + (ys - 0.5 * h) ** 2
    light = 1.0 + 0.3 * np.exp(-r2 / (2 * (0.3 * w) ** 2))
    return np.array([0.45, 0.50, 0.55], np.float32) * light[..., None]


def wood_table(rng, shape) -> np.ndarray:
    """Brown wood grain: wavy sinusoid stripes whose brightness and saturation vary together."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    phase = (xs + 12 * SS * np.sin(ys / (45 * SS)) + 4 * SS * np.sin(ys / (9 * SS))) / (23 * SS)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    light = np.array([0.42, 0.62, 0.80], np.float32)  # BGR, light wood
    dark = np.array([0.20, 0.34, 0.52], np.float32)
    return light + (dark - light) * grain[..., None]


def sample_texture(rng, size=(256, 192)) -> np.ndarray:
    """A blue-green woven-looking texture with blotches (kept far from table colours)."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    weave = 0.5 + 0.25 * np.sin(xs / 2.0) * np.sin(ys / 2.0)
    blotch = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 6.0)
    blotch = (blotch - blotch.min()) / (np.ptp(blotch) + 1e-9)
    b = 0.55 + 0.25 * blotch * weave
    g = 0.35 + 0.2 * weave
    r = 0.10 + 0.08 * blotch
    return np.stack([b, g, r], axis=-1).astype(np.float32)


def render(table_fn, corners, seed=0, noise=0.015, spots=False):
    """(image, truth mask): the texture mapped onto quad ``corners`` (x, y) over the table."""
    rng = np.random.default_rng(seed)
    tex = sample_texture(rng)
    if spots:  # table-coloured spots inside the sample: holes the segmenter must fill
        for cx, cy in ((60, 60), (170, 120), (120, 40)):
            cv2.circle(tex, (cx, cy), 9, (0.55, 0.60, 0.64), -1)
    th, tw = tex.shape[:2]
    big = (W * SS, H * SS)
    dst = (np.asarray(corners, np.float32) + 0.5) * SS - 0.5
    src = np.array([[0, 0], [tw - 1, 0], [tw - 1, th - 1], [0, th - 1]], np.float32)
    Hm = cv2.getPerspectiveTransform(src, dst)
    warped = cv2.warpPerspective(tex, Hm, big, flags=cv2.INTER_LINEAR)
    inside = np.zeros((H * SS, W * SS), np.uint8)
    cv2.fillConvexPoly(inside, np.rint(dst * 16).astype(np.int32), 1, cv2.LINE_8, shift=4)
    table = table_fn(rng, (H * SS, W * SS))
    hi = np.where(inside[..., None] > 0, warped, table)
    image = cv2.resize(hi, (W, H), interpolation=cv2.INTER_AREA)
    coverage = cv2.resize(inside.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    image = image + rng.normal(0, noise, image.shape).astype(np.float32)
    return np.clip(image, 0, 1).astype(np.float32), coverage >= 0.5


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


QUAD = [(95, 70), (318, 58), (335, 240), (80, 228)]  # inside the frame, perspective
CROSSING = [(170, 70), (470, 95), (455, 345), (150, 320)]  # leaves through right and bottom


@pytest.mark.parametrize(
    "table_fn,corners,case",
    [
        (plain_table, QUAD, "plain"),
        (wood_table, QUAD, "wood"),
        (wood_table, CROSSING, "wood_crossing"),
        (plain_table, CROSSING, "plain_crossing"),
    ],
)
def test_segments_sample(table_fn, corners, case):
    image, truth = render(table_fn, corners)
    seg = segment_floodfill(image)
    score = iou(seg.mask, truth)
    assert score >= 0.99, f"{case}: IoU {score:.4f}"  # the brief asks 0.98; edges refined
    touches = set(seg.record["touches_border"])
    assert touches == ({"right", "bottom"} if corners is CROSSING else set())
    assert abs(seg.record["area_fraction"] - truth.mean()) < 0.01


def test_border_samples_on_the_sample_are_outliers():
    image, truth = render(wood_table, CROSSING)
    band, px = border_pixels((H, W), 0.03)
    assert px == 9
    lab = to_lab(image)
    on_sample = truth[band]
    mean, cov, inliers = fit_background(lab[band], 3.0, 0.5)
    assert on_sample.mean() > 0.15  # a real share of the border is sample
    assert not np.any(inliers & on_sample)  # none of them is a seed
    assert inliers[~on_sample].mean() > 0.9  # nearly all table pixels are


def test_table_coloured_spots_inside_the_sample_stay_sample():
    image, truth = render(plain_table, QUAD, spots=True)
    seg = segment_floodfill(image)
    assert iou(seg.mask, truth) >= 0.98
    table_colour = np.array([0.55, 0.60, 0.64], np.float32)
    lookalike = truth & (np.linalg.norm(image - table_colour, axis=2) < 0.05)
    assert lookalike.sum() > 400  # the three spots, about 8 px in radius
    assert seg.mask[lookalike].all()


def test_invalid_pixels_are_unknown_not_background_nor_sample():
    image, truth = render(plain_table, QUAD)
    valid = np.ones((H, W), bool)
    valid[:, :40] = False  # a strip no frame covered
    valid[150:160, 60:200] = False  # a gap that enters the sample
    image = image.copy()
    image[~valid] = 0.0
    seg = segment_floodfill(image, valid)
    assert not np.any(seg.mask & ~valid)
    assert iou(seg.mask, truth & valid) >= 0.98
    assert seg.record["unknown_px"] == int((~valid).sum())


def test_wood_grain_is_all_background():
    """The model must accept the grain's whole range of colours: no stripes left over."""
    image, truth = render(wood_table, QUAD)
    seg = segment_floodfill(image)
    assert seg.record["background_fraction"] > 0.98 * (1 - truth.mean())
    assert seg.record["components_dropped"] <= 3


def test_local_background_follows_uneven_lighting():
    image, truth = render(lamp_table, CROSSING)
    seg = segment_floodfill(image)
    assert iou(seg.mask, truth) >= 0.98
    assert seg.record["refine_passes"] >= 2
    # one global colour model from the border leaves the bright table round the sample
    global_only = segment_floodfill(image, refine_passes=0)
    assert iou(global_only.mask, truth) < 0.9


def write_capture(root, image):
    (root / "frames").mkdir(parents=True)
    cv2.imwrite(str(root / "frames/0000.png"), np.rint(image * 255).astype(np.uint8))
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "frames": [{"image": "frames/0000.png"}]})
    )
    return open_capture(root)


def test_stage_records_and_debug(tmp_path):
    image, truth = render(wood_table, QUAD)
    capture = write_capture(tmp_path / "cap", image)
    pictures = {}
    ctx = StageContext(
        "segment",
        FloodfillSegmenter.defaults(),
        seed=0,
        debug_writer=lambda n, im: pictures.__setitem__(n, im),
    )
    out = FloodfillSegmenter().run(ctx, capture=capture, diffuse=Image(image))["mask"]
    assert out.mask.dtype == bool and out.mask.shape == (H, W)
    assert iou(out.mask, truth) >= 0.98
    rec = ctx.record
    x, y, w, h = rec["bbox_xywh"]
    assert abs(x - 80) <= 2 and abs(y - 58) <= 2 and abs(x + w - 336) <= 2
    assert rec["border_inlier_fraction"] > 0.9 and rec["touches_border"] == []
    assert set(pictures) == {"segment-mask", "segment-distance"}
    overlay = mask_overlay(image, out.mask)
    assert overlay.dtype == np.uint8 and overlay.shape == (H, W, 3)


def test_plain_table_without_sample_is_a_stage_error(tmp_path):
    rng = np.random.default_rng(3)
    image = np.clip(plain_table(rng, (H, W)) + rng.normal(0, 0.015, (H, W, 3)), 0, 1)
    image = image.astype(np.float32)
    capture = write_capture(tmp_path / "cap", image)
    ctx = StageContext("segment", FloodfillSegmenter.defaults(), seed=0)
    with pytest.raises(StageError) as err:
        FloodfillSegmenter().run(ctx, capture=capture, diffuse=Image(image))
    assert "capture.yaml" in str(err.value) and "tolerance" in str(err.value)


def test_fast_distance_and_covariance_equal_the_plain_numpy_formulas():
    rng = np.random.default_rng(4)
    lab = (rng.random((60, 80, 3)) * [100, 40, 40] - [0, 20, 20]).astype(np.float32)
    mean = np.array([50.0, 3.0, -2.0])
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + np.eye(3)
    diff = lab.reshape(-1, 3).astype(np.float64) - mean
    expected = np.sqrt(np.einsum("ij,jk,ik->i", diff, np.linalg.inv(cov), diff)).reshape(60, 80)
    assert np.allclose(mahalanobis(lab, mean, cov), expected, rtol=1e-4, atol=1e-4)
    mask = rng.random((60, 80)) > 0.3
    m, c, n = masked_mean_cov(lab, mask)
    assert n == mask.sum()
    assert np.allclose(m, lab[mask].mean(axis=0), atol=1e-4)
    assert np.allclose(c, np.cov(lab[mask].astype(np.float64), rowvar=False), rtol=1e-5, atol=1e-4)


def test_edge_refinement_in_the_band_box_equals_the_whole_image_rule():
    """The band-only edge refinement decides every boundary pixel as the whole-image
    formulation of its docstring does."""
    image, truth = render(plain_table, QUAD, seed=2)
    grown = cv2.dilate(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    valid = np.ones_like(truth)
    got = refine_edges(image, grown, valid)
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)  # noqa
    m8 = grown.astype(np.uint8)
    inner = cv2.erode(m8, disk(2)).astype(np.float32)
    outer = 1 - cv2.dilate(m8, disk(2)).astype(np.float32)
    band = (cv2.dilate(m8, disk(1)) ^ cv2.erode(m8, disk(1))).astype(bool)
    blur = lambda x: cv2.GaussianBlur(x, (0, 0), 3.0)  # noqa: E731
    sample = blur(image * inner[..., None]) / np.maximum(blur(inner), 1e-6)[..., None]
    backgr = blur(image * outer[..., None]) / np.maximum(blur(outer), 1e-6)[..., None]
    d = sample - backgr
    alpha = ((image - backgr) * d).sum(axis=2) / np.maximum((d * d).sum(axis=2), 1e-12)
    decide = band & (blur(inner) > 0.05) & (blur(outer) > 0.05) & ((d * d).sum(axis=2) >= 0.04**2)
    expected = grown.copy()
    expected[decide] = alpha[decide] >= 0.5
    assert (got != expected).sum() == 0
    assert iou(got, truth) > iou(grown, truth)


def test_printed_marks_touching_a_plain_sample_are_cut_off_when_asked():
    """A plain grey sample on a light plate with black dots and strokes, some touching the
    sample: the flood fill makes them sample; ``sample_tolerance`` cuts them off again."""
    h, w = 240, 320
    image = np.full((h, w, 3), 0.85, np.float32)
    for (x, y), r in (((88, 100), 12), ((232, 150), 10), ((40, 40), 8), ((160, 183), 9)):
        cv2.circle(image, (x, y), r, (0.1, 0.1, 0.1), -1, cv2.LINE_AA)
    cv2.line(image, (234, 70), (300, 30), (0.1, 0.1, 0.1), 5, cv2.LINE_AA)
    truth = np.zeros((h, w), np.uint8)  # the sample lies on the plate, over its marks
    quad = np.array([[90, 60], [230, 55], [235, 180], [85, 185]], np.int32)
    cv2.fillConvexPoly(truth, quad, 1)
    image[truth > 0] = (0.55, 0.57, 0.6)
    image = np.clip(image + np.random.default_rng(0).normal(0, 0.01, image.shape), 0, 1)
    image = image.astype(np.float32)
    truth = truth.astype(bool)
    plain = segment_floodfill(image)
    cut = segment_floodfill(image, sample_tolerance=4.0)
    assert iou(plain.mask, truth) < 0.95
    assert iou(cut.mask, truth) > 0.98
    assert cut.record["foreign_px_dropped"] > 500
