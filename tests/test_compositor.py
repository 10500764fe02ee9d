"""Compositor stages on synthetic captures: a smooth texture seen through known homographies,
each frame carrying a bright highlight at a different place."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.geometry import warp_to_reference
from difftex.plugins.composite.minimum import (
    LumaMinCompositor,
    MedianCompositor,
    MinCompositor,
    PercentileCompositor,
    ReferenceCompositor,
    composite_luma_min,
    composite_median,
    composite_min,
    composite_percentile,
    luminance,
    min_over_frames,
)
from difftex.stage import StageContext

W, H = 200, 150


def textured_reference(seed: int = 0) -> np.ndarray:
    """A smooth colour texture (blurred noise plus gradients) in [0.15, 0.6], BGR float32."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((H, W, 3)).astype(np.float32), (0, 0), 3.0)
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    grad = np.stack([xs / W, ys / H, 0.5 * (xs / W + ys / H)], axis=-1)
    return (0.15 + 0.3 * noise + 0.15 * grad).astype(np.float32)


def highlight(cx: float, cy: float, radius: float = 30.0, peak: float = 0.4) -> np.ndarray:
    """A soft, nearly white disk in reference coordinates (H x W x 1)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    r = np.hypot(xs - cx, ys - cy)
    blob = np.clip((radius - r) / 6.0, 0.0, 1.0)  # 6 px soft edge
    return (peak * blob)[..., None].astype(np.float32)


# frame -> reference homographies: small rotations, shifts, a little perspective
HOMOGRAPHIES = [
    np.eye(3),
    np.array([[1.0, 0.02, 4.0], [-0.02, 1.0, -3.0], [0.0, 0.0, 1.0]]),
    np.array([[0.98, 0.0, 6.0], [0.01, 0.99, 5.0], [5e-5, 0.0, 1.0]]),
    np.array([[1.01, -0.03, -5.0], [0.03, 1.01, 2.0], [0.0, 4e-5, 1.0]]),
    np.array([[1.0, 0.0, -3.5], [0.0, 1.0, -4.5], [0.0, 0.0, 1.0]]),
    np.array([[0.99, 0.01, 2.5], [-0.01, 0.98, 6.5], [-3e-5, 2e-5, 1.0]]),
]
# highlight centres in reference pixels, 20 px apart: the middle ones are lit in 3 of 6 frames
CENTRES = [(60, 75), (80, 75), (100, 75), (120, 75), (140, 75), (70, 95)]


def frame_from_reference(truth_with_light: np.ndarray, H_frame_to_ref: np.ndarray) -> np.ndarray:
    """What a camera with that homography sees: frame(x) = reference(H x)."""
    return cv2.warpPerspective(
        truth_with_light,
        H_frame_to_ref,
        (W, H),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )


def make_frames(truth: np.ndarray) -> list[np.ndarray]:
    return [
        np.clip(frame_from_reference(truth + highlight(*c), Hm), 0, 1)
        for c, Hm in zip(CENTRES, HOMOGRAPHIES)
    ]


def mse8(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    d = ((a.astype(np.float64) - b) * 255.0) ** 2
    d = d.mean(axis=2)
    return float(d[where].mean() if where is not None else d.mean())


def write_capture(root, frames: list[np.ndarray], reference: int = 0):
    (root / "frames").mkdir(parents=True)
    entries = []
    for i, f in enumerate(frames):
        name = f"frames/{i:04d}.png"
        cv2.imwrite(str(root / name), np.clip(np.rint(f * 255), 0, 255).astype(np.uint8))
        entries.append({"image": name, "time": float(i)})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": reference, "frames": entries})
    )
    return open_capture(root)


@pytest.fixture(scope="module")
def scene():
    truth = textured_reference()
    return truth, make_frames(truth)


def interior() -> np.ndarray:
    """Reference pixels that every frame covers (away from the warped borders)."""
    m = np.zeros((H, W), dtype=bool)
    m[12 : H - 12, 12 : W - 12] = True
    return m


def lit_region() -> np.ndarray:
    lit = np.zeros((H, W), dtype=bool)
    for c in CENTRES:
        lit |= highlight(*c)[..., 0] > 0.05
    return lit


def warped_frames(frames):
    return [warp_to_reference(f, Hm, (W, H)) for f, Hm in zip(frames, HOMOGRAPHIES)]


def test_min_removes_moving_highlights(scene):
    truth, frames = scene
    image, valid = composite_min(warped_frames(frames))
    assert valid.all()  # the reference (identity) covers everything
    region = interior()
    assert mse8(image, truth, region) < 1.0
    assert mse8(frames[0], truth, region) > 50.0  # the reference alone keeps its highlight
    lit = lit_region() & region
    assert mse8(image, truth, lit) < 1.5
    # the median keeps the highlight where half the frames are lit
    median, _ = composite_median(warped_frames(frames))
    assert mse8(median, truth, lit) > 5 * mse8(image, truth, lit)
    assert mse8(median, truth, lit) > 20.0


def test_min_over_frames_and_stage_on_a_capture(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames)
    homs = {i: Hm for i, Hm in enumerate(HOMOGRAPHIES) if i != 0}  # reference: identity implied
    image, valid = min_over_frames(capture, homs, range(len(frames)))
    region = interior()
    assert mse8(image, truth, region) < 1.0
    alignment = Alignment(homographies={i: Hm for i, Hm in enumerate(HOMOGRAPHIES)})
    scores = Scores(ncc={i: 0.9 for i in range(6)}, kept=[0, 1, 2, 3, 4, 5])
    ctx = StageContext("composite", MinCompositor.defaults(), seed=0)
    out = MinCompositor().run(ctx, capture=capture, alignment=alignment, scores=scores)["diffuse"]
    np.testing.assert_array_equal(out.pixels, image)
    assert out.pixels.shape == (H, W, 3) and out.pixels.dtype == np.float32
    assert out.valid.all()
    assert ctx.record["frames_used"] == [0, 1, 2, 3, 4, 5]
    assert ctx.record["coverage_fraction"] == 1.0
    # the reference's highlight (disk of radius 30, peak 0.4 = 102 levels) was removed
    assert 0.08 < ctx.record["highlight_removed_fraction"] < 0.15
    assert ctx.record["max_darkening_levels"] > 90


def test_stage_skips_frames_without_homography_or_unreadable(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames)
    (tmp_path / "cap" / "frames" / "0003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    alignment = Alignment(
        homographies={i: HOMOGRAPHIES[i] for i in (0, 1, 2, 3, 4)}, dropped={4: "too few inliers"}
    )
    scores = Scores(ncc={}, kept=[1, 2, 3, 4, 5])  # reference missing from kept: added anyway
    ctx = StageContext("composite", MinCompositor.defaults(), seed=0)
    out = MinCompositor().run(ctx, capture=capture, alignment=alignment, scores=scores)["diffuse"]
    assert ctx.record["frames_used"] == [0, 1, 2]
    assert set(ctx.record["frames_skipped"]) == {"3", "4", "5"}
    assert "homography" in ctx.record["frames_skipped"]["5"]
    assert len(ctx.warnings) == 3
    expected, _ = min_over_frames(capture, dict(enumerate(HOMOGRAPHIES)), [0, 1, 2])
    np.testing.assert_array_equal(out.pixels, expected)


def test_invalid_pixels_never_darken_the_minimum():
    rng = np.random.default_rng(1)
    a = rng.uniform(0.3, 0.9, (20, 30, 3)).astype(np.float32)
    b = rng.uniform(0.3, 0.9, (20, 30, 3)).astype(np.float32)
    valid_a = np.ones((20, 30), bool)
    valid_b = np.zeros((20, 30), bool)
    valid_b[:, :15] = True
    b[:, 15:] = 0.0  # black border of a warped frame
    image, valid = composite_min([(a, valid_a), (b, valid_b)])
    np.testing.assert_array_equal(image[:, 15:], a[:, 15:])
    np.testing.assert_array_equal(image[:, :15], np.minimum(a, b)[:, :15])
    assert valid.all()
    # pixels no frame covers: 0 and invalid
    valid_a[5, 5] = False
    valid_b[5, 5] = False
    image, valid = composite_min([(a, valid_a), (b, valid_b)])
    assert not valid[5, 5] and valid.sum() == 20 * 30 - 1
    np.testing.assert_array_equal(image[5, 5], 0.0)


def test_warped_frame_border_respected_through_the_stage(scene, tmp_path):
    """A frame shifted by 40 px covers only part of the reference; outside it the minimum must
    be the other frames' values, not the black border."""
    truth, _ = scene
    shift = np.array([[1.0, 0.0, 40.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    frames = [truth, np.clip(frame_from_reference(truth, shift) * 0.5, 0, 1)]
    capture = write_capture(tmp_path / "cap", frames)
    alignment = Alignment(homographies={0: np.eye(3), 1: shift})
    ctx = StageContext("composite", {}, seed=0)
    out = MinCompositor().run(
        ctx, capture=capture, alignment=alignment, scores=Scores(ncc={1: 0.9}, kept=[0, 1])
    )["diffuse"]
    left = out.pixels[:, :38]  # frame 1 does not reach x < 40
    assert left.min() > 0.1
    assert mse8(left, truth[:, :38]) < 0.5
    right = out.pixels[:, 45:]  # the darker frame wins where it covers
    assert mse8(right, 0.5 * truth[:, 45:]) < 1.0


def test_percentile_q0_is_the_minimum_and_matches_numpy():
    rng = np.random.default_rng(2)
    frames = [
        (rng.random((17, 23, 3)).astype(np.float32), rng.random((17, 23)) > 0.3) for _ in range(7)
    ]
    lo, valid_lo = composite_percentile(frames, 0.0, rows_per_band=5)
    mn, valid_mn = composite_min(frames)
    np.testing.assert_array_equal(lo, mn)
    np.testing.assert_array_equal(valid_lo, valid_mn)
    stack = np.stack([np.where(v[..., None], f, np.nan) for f, v in frames])
    for q in (30.0, 50.0, 100.0):
        got, valid = composite_percentile(frames, q, rows_per_band=4)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels
            want = np.nanpercentile(stack, q, axis=0)
        np.testing.assert_allclose(got[valid], want[valid], atol=1e-6)
        assert np.all(got[~valid] == 0)


def test_percentile_stage_between_min_and_median(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames)
    alignment = Alignment(homographies=dict(enumerate(HOMOGRAPHIES)))
    scores = Scores(ncc={}, kept=list(range(6)))
    results = {}
    for cls, params in (
        (MinCompositor, {}),
        (PercentileCompositor, {"q": 30.0}),
        (MedianCompositor, {}),
    ):
        ctx = StageContext("c", cls.defaults() | params, seed=0)
        results[cls.name] = (
            cls().run(ctx, capture=capture, alignment=alignment, scores=scores)["diffuse"].pixels
        )
    lit = lit_region() & interior()
    errors = [
        mse8(results[n], truth, lit)
        for n in ("compositor.min", "compositor.percentile", "compositor.median")
    ]
    assert errors[0] < errors[1] < errors[2]


def test_luma_min_keeps_each_pixel_colour_from_one_frame():
    a = np.empty((4, 5, 3), np.float32)
    a[:] = (0.2, 0.8, 0.8)  # BGR: dark blue channel, bright green and red (luma 0.757)
    b = np.empty((4, 5, 3), np.float32)
    b[:] = (0.8, 0.2, 0.8)  # bright blue, dark green (luma 0.371)
    b[0, 0] = (0.9, 0.9, 0.9)  # here a is darker
    ok = np.ones((4, 5), bool)
    image, valid, source = composite_luma_min([(a, ok), (b, ok)])
    assert valid.all()
    np.testing.assert_array_equal(image[0, 0], a[0, 0])
    np.testing.assert_array_equal(image[1:], b[1:])
    assert source[0, 0] == 0 and (source[1:] == 1).all()
    # a per-channel minimum would invent a colour that neither frame saw
    assert not np.allclose(composite_min([(a, ok), (b, ok)])[0][2, 2], b[2, 2])
    np.testing.assert_allclose(
        luminance(b)[1, 1], 0.0722 * 0.8 + 0.7152 * 0.2 + 0.2126 * 0.8, rtol=1e-6
    )


def test_luma_min_stage_on_highlights(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames)
    ctx = StageContext("c", {}, seed=0)
    out = LumaMinCompositor().run(
        ctx,
        capture=capture,
        alignment=Alignment(homographies=dict(enumerate(HOMOGRAPHIES))),
        scores=Scores(ncc={}, kept=list(range(6))),
    )["diffuse"]
    assert mse8(out.pixels, truth, lit_region() & interior()) < 3.0
    share = ctx.record["pixel_share"]
    assert set(share) == {str(i) for i in range(6)}
    assert abs(sum(share.values()) - 1.0) < 1e-9


def test_reference_compositor_is_the_reference_frame(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames, reference=2)
    ctx = StageContext("c", {}, seed=0)
    out = ReferenceCompositor().run(
        ctx, capture=capture, alignment=Alignment(homographies={}), scores=Scores(ncc={}, kept=[2])
    )["diffuse"]
    np.testing.assert_array_equal(out.pixels, capture.load(2))
    assert out.valid.all() and ctx.record["frames_used"] == [2]


def test_debug_pictures(scene, tmp_path):
    truth, frames = scene
    capture = write_capture(tmp_path / "cap", frames)
    pictures = {}
    ctx = StageContext(
        "composite", {}, seed=0, debug_writer=lambda name, image: pictures.__setitem__(name, image)
    )
    MinCompositor().run(
        ctx,
        capture=capture,
        alignment=Alignment(homographies=dict(enumerate(HOMOGRAPHIES))),
        scores=Scores(ncc={}, kept=list(range(6))),
    )
    assert set(pictures) == {"composite-aligned", "composite-composite"}
    sheet = pictures["composite-aligned"]
    assert sheet.dtype == np.uint8 and sheet.shape[0] > 2 * 150 and sheet.shape[1] > 3 * 200
