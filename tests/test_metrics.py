"""difftex.metrics on synthetic images whose right answers are known in closed form."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from difftex import metrics as m
from difftex.capture import Truth


def smooth_texture(h, w, seed=0, cells=12):
    """Seeded smooth colour texture in [0.15, 0.75] (structure at every scale ECC needs)."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((max(h // cells, 2), max(w // cells, 2), 3)).astype(np.float32)
    image = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    image = cv2.GaussianBlur(image, (0, 0), 1.5)
    return np.clip(0.15 + 0.6 * image, 0.0, 1.0).astype(np.float32)


def translate(image, dx, dy):
    warp = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(
        image,
        warp,
        (image.shape[1], image.shape[0]),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


QUAD = np.array([[40.0, 30.0], [150.0, 38.0], [145.0, 110.0], [35.0, 100.0]])


# ----------------------------------------------------------------------------- basics


def test_levels_accept_float_uint8_uint16_alike():
    f = np.array([[0.0, 1.0, 0.2]], np.float32)
    assert np.allclose(m.to_levels(f), [[0, 255, 51]], atol=1e-4)
    assert np.array_equal(m.to_levels(np.array([[0, 255]], np.uint8)), [[0, 255]])
    assert np.allclose(m.to_levels(np.array([[0, 65535, 257]], np.uint16)), [[0, 255, 1]])


def test_psnr_of_known_mse_and_cap():
    assert m.psnr(255.0**2 / 100.0) == pytest.approx(20.0)
    assert m.psnr(1.0) == pytest.approx(48.1308, abs=1e-3)
    assert m.psnr(0.0) == m.PSNR_CAP_DB


# ----------------------------------------------------------------------------- quad mask


def test_quad_mask_covers_centres_strictly_inside_the_edges():
    # material edges at x = 10 and 30, y = 10 and 20: centres 11..29 x 11..19 are inside
    corners = [[10, 10], [30, 10], [30, 20], [10, 20]]
    mask = m.quad_mask((40, 50), corners)
    ys, xs = np.nonzero(mask)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (11, 29, 11, 19)
    assert mask.sum() == 19 * 9
    eroded = m.quad_mask((40, 50), corners, erode_px=3)
    ys, xs = np.nonzero(eroded)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (14, 26, 14, 16)
    assert eroded.sum() == 13 * 3


def test_quad_mask_is_sub_pixel_and_winding_free():
    corners = [[10.6, 10.6], [30.4, 10.6], [30.4, 20.4], [10.6, 20.4]]
    mask = m.quad_mask((40, 50), corners)
    assert mask.sum() == 20 * 10  # centres 11..30 x 11..20
    assert np.array_equal(mask, m.quad_mask((40, 50), corners[::-1]))


def test_quad_mask_of_tilted_quad_matches_its_area():
    mask = m.quad_mask((140, 200), QUAD)
    x, y = QUAD[:, 0], QUAD[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert abs(mask.sum() - area) < 0.02 * area
    # eroding by e removes about perimeter * e
    perimeter = np.linalg.norm(QUAD - np.roll(QUAD, -1, axis=0), axis=1).sum()
    removed = mask.sum() - m.quad_mask((140, 200), QUAD, erode_px=3).sum()
    assert removed == pytest.approx(3 * perimeter, rel=0.05)


def test_quad_partly_outside_the_image_is_clipped():
    mask = m.quad_mask((20, 20), [[-10, -10], [10, -10], [10, 10], [-10, 10]])
    assert mask.sum() == 10 * 10  # centres 0..9


# ----------------------------------------------------------------------------- diffuse


def test_diffuse_mse_identical_is_zero_and_offset_is_d_squared():
    truth = smooth_texture(140, 200)
    assert m.diffuse_mse(truth, truth, QUAD) == 0.0
    truth8 = np.clip(np.rint(truth * 255), 0, 255).astype(np.uint8)
    for d in (1, 5, 12):
        brighter = truth8 + np.uint8(d)
        assert m.diffuse_mse(brighter, truth8, QUAD) == pytest.approx(d * d)
        assert m.diffuse_mse(
            brighter.astype(np.float32) / 255, truth8.astype(np.float32) / 255, QUAD
        ) == pytest.approx(d * d, rel=1e-6)
        # against the unrounded truth the rounding error adds its variance, 1/12
        assert m.diffuse_mse(brighter, truth, QUAD) == pytest.approx(d * d + 1 / 12, abs=0.03)


def test_diffuse_mse_ignores_background_and_the_eroded_rim():
    truth = np.full((60, 80, 3), 0.5, np.float32)
    corners = [[20, 10], [60, 10], [60, 50], [20, 50]]
    diffuse = truth.copy()
    diffuse[:, :22] = 1.0  # background and 2 px of rim: not scored
    diffuse[:, 23] = 0.5 + 4 / 255  # 3 px inside: distance 3, still not scored
    diffuse[:, 24] = 0.5 + 6 / 255  # 4 px inside: scored
    assert m.diffuse_mse(diffuse, truth, corners, erode_px=0) > 100
    inner = m.quad_mask(truth.shape, corners, 3)
    expected = 36.0 * inner[:, 24].sum() / inner.sum()
    assert m.diffuse_mse(diffuse, truth, corners) == pytest.approx(expected, rel=1e-4)


def test_diffuse_mse_without_pixels_raises():
    truth = np.zeros((20, 20, 3), np.float32)
    with pytest.raises(ValueError, match="no pixel"):
        m.diffuse_mse(truth, truth, [[2, 2], [6, 2], [6, 6], [2, 6]])  # 4 px wide, eroded by 3


# ----------------------------------------------------------------------------- corners


def test_corner_error_best_cyclic_shift():
    assert m.corner_error(QUAD, QUAD) == 0.0
    for s in range(4):
        shifted = np.roll(QUAD, -s, axis=0)  # fitted[i] = true[(i + s) % 4]
        assert m.best_corner_shift(shifted, QUAD) == (s, 0.0)
    assert m.corner_error(QUAD + [3.0, 4.0], QUAD) == pytest.approx(5.0)
    offsets = np.array([[1.0, 0], [0, 2.0], [-3.0, 0], [0, 0]])
    assert m.corner_error(np.roll(QUAD, -1, axis=0) + offsets, QUAD) == pytest.approx(1.5)


def test_reversed_winding_is_not_forgiven():
    assert m.corner_error(QUAD[::-1], QUAD) > 20


# ----------------------------------------------------------------------------- SSIM


def test_ssim_identical_is_one_and_noise_lowers_it():
    image = smooth_texture(90, 120)
    assert m.ssim(image, image) == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(3)
    light = np.clip(image + rng.normal(0, 5 / 255, image.shape), 0, 1).astype(np.float32)
    heavy = np.clip(image + rng.normal(0, 30 / 255, image.shape), 0, 1).astype(np.float32)
    s_light, s_heavy = m.ssim(light, image), m.ssim(heavy, image)
    assert 0.0 < s_heavy < s_light < 1.0
    assert s_heavy < 0.6


def test_ssim_of_constant_images_is_the_luminance_term():
    a = np.full((30, 30, 3), 100, np.uint8)
    b = np.full((30, 30, 3), 120, np.uint8)
    c1 = (0.01 * 255) ** 2
    assert m.ssim(a, b) == pytest.approx((2 * 100 * 120 + c1) / (100**2 + 120**2 + c1))


def test_ssim_with_mask_scores_only_the_region():
    a = smooth_texture(60, 80)
    b = a.copy()
    b[:, 40:] = 1.0 - b[:, 40:]
    left = np.zeros((60, 80), bool)
    left[:, :30] = True
    assert m.ssim(a, b, left) == pytest.approx(1.0, abs=1e-9)
    assert m.ssim(a, b) < 0.8


# ----------------------------------------------------------------------------- texture


def test_texture_mse_zero_for_identical_and_offset_squared():
    truth = smooth_texture(90, 120)
    assert m.texture_mse(truth, truth) == 0.0
    truth8 = np.rint(truth * 255).astype(np.uint8)
    assert m.texture_mse(truth8 + np.uint8(7), truth8) == pytest.approx(49.0)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rotated_texture_scores_like_unrotated(k):
    truth = smooth_texture(90, 120)
    rotated = np.ascontiguousarray(np.rot90(truth, k))
    assert m.best_texture_rotation(rotated, truth) == (k, 0.0)
    noisy = np.clip(truth + 0.02, 0, 1)
    assert m.texture_mse(np.ascontiguousarray(np.rot90(noisy, k)), truth) == pytest.approx(
        m.texture_mse(noisy, truth), rel=1e-6
    )


def test_texture_at_another_size_is_compared_to_resampled_truth():
    truth = smooth_texture(180, 240)
    small = cv2.resize(
        np.ascontiguousarray(np.rot90(truth, 1)), (60, 80), interpolation=cv2.INTER_AREA
    )
    k, value = m.best_texture_rotation(small, truth)
    assert k == 1 and value < 1e-6
    stretched = cv2.resize(truth, (200, 100), interpolation=cv2.INTER_AREA)
    assert m.texture_mse(stretched, truth) < 1e-6


def test_shifted_texture_is_forgiven_only_by_the_aligned_score():
    truth = smooth_texture(150, 200)
    shifted = translate(truth, 2.0, -1.5)
    unaligned = m.texture_mse(shifted, truth)
    alignment = m.align_truth_to_texture(shifted, truth)
    aligned = m.texture_mse_aligned(shifted, truth, alignment=alignment)
    assert alignment.converged and alignment.reason is None
    assert unaligned > 20.0
    assert aligned < 0.05
    # the homography maps texture pixels to truth pixels: texture (x, y) shows truth (x-2, y+1.5)
    assert alignment.homography[0, 2] == pytest.approx(-2.0, abs=0.05)
    assert alignment.homography[1, 2] == pytest.approx(1.5, abs=0.05)
    assert alignment.correlation > 0.99


def test_aligned_score_handles_rotation_perspective_and_gain():
    truth = smooth_texture(150, 200, seed=5)
    warp = np.array([[1.01, 0.01, 1.2], [-0.008, 0.99, 0.7], [2e-5, -1e-5, 1.0]])
    texture = cv2.warpPerspective(truth, warp, (200, 150), borderMode=cv2.BORDER_REFLECT)
    texture = np.ascontiguousarray(np.rot90(np.clip(texture + 3 / 255, 0, 1), 2))
    alignment = m.align_truth_to_texture(texture, truth)
    assert alignment.rotation == 2 and alignment.converged
    # only the 3-level offset is left, inside the interior
    assert m.texture_mse_aligned(texture, truth, alignment=alignment) == pytest.approx(9.0, abs=0.5)
    assert m.texture_mse(texture, truth) > 20.0


def test_aligned_identical_texture_is_zero():
    truth = smooth_texture(90, 120)
    assert m.texture_mse_aligned(truth, truth) < 1e-6


def test_ecc_failure_falls_back_to_unaligned_interior_and_says_so():
    rng = np.random.default_rng(1)
    flat = np.full((90, 120, 3), 0.5, np.float32)
    noise = rng.random((90, 120, 3)).astype(np.float32)
    alignment = m.align_truth_to_texture(noise, flat)
    assert not alignment.converged and "ECC" in alignment.reason
    assert np.array_equal(alignment.homography, np.eye(3))
    interior = m.interior_mask(noise.shape)
    assert m.texture_mse_aligned(noise, flat, alignment=alignment) == pytest.approx(
        m.mse(noise, flat, interior)
    )
    json.dumps(alignment.info())


def test_interior_mask_leaves_out_five_percent():
    mask = m.interior_mask((100, 200))
    ys, xs = np.nonzero(mask)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 189, 5, 94)


# ----------------------------------------------------------------------------- highlights


def painted_highlight(amplitude=40):
    """Truth (uint8), a reference frame with a disc of +amplitude levels inside QUAD, the disc."""
    truth = np.rint(smooth_texture(140, 200) * 255).astype(np.uint8)
    disc = np.zeros(truth.shape[:2], np.uint8)
    cv2.circle(disc, (95, 70), 15, 1, -1)
    reference = truth.copy()
    reference[disc > 0] += np.uint8(amplitude)
    return truth, reference, disc > 0


def test_highlight_residual_of_reference_is_the_painted_amplitude():
    truth, reference, disc = painted_highlight(40)
    assert m.highlight_mask(truth, reference, QUAD).sum() == disc.sum()
    assert m.highlight_residual(reference, truth, reference, QUAD) == pytest.approx(40.0)
    assert m.highlight_residual(truth, truth, reference, QUAD) == 0.0
    half = truth.copy()
    half[disc] += np.uint8(10)
    half[~disc] += np.uint8(30)  # errors away from highlights do not count
    assert m.highlight_residual(half, truth, reference, QUAD) == pytest.approx(10.0)
    darker = truth.astype(np.int16) - 20  # negative errors are not residue
    assert (
        m.highlight_residual(np.clip(darker, 0, 255).astype(np.uint8), truth, reference, QUAD)
        == 0.0
    )


def test_weak_highlight_and_highlight_outside_the_quad_are_not_counted():
    truth, weak, _ = painted_highlight(8)  # 8 levels <= threshold 10
    assert m.highlight_mask(truth, weak, QUAD).sum() == 0
    assert m.highlight_residual(weak, truth, weak, QUAD) == 0.0
    outside = truth.copy()
    outside[:20, :20] += np.uint8(50)
    assert m.highlight_mask(truth, outside, QUAD).sum() == 0


# ----------------------------------------------------------------------------- entry point


def write_truth(
    tmp_path,
    diffuse_reference=None,
    diffuse_texture=None,
    corners=QUAD,
    diffuse_floor_reference=None,
    diffuse_floor_texture=None,
):
    raw = {"difftex_truth": 1}
    for key, image in (
        ("diffuse_reference", diffuse_reference),
        ("diffuse_texture", diffuse_texture),
        ("diffuse_floor_reference", diffuse_floor_reference),
        ("diffuse_floor_texture", diffuse_floor_texture),
    ):
        if image is not None:
            cv2.imwrite(str(tmp_path / f"{key}.png"), image)
            raw[key] = f"{key}.png"
    return Truth(
        root=tmp_path,
        raw=raw,
        material_corners=None if corners is None else np.asarray(corners, float),
    )


def test_compute_metrics_full(tmp_path):
    truth_ref, reference, disc = painted_highlight(40)
    truth_tex = np.rint(smooth_texture(150, 200, seed=2) * 255).astype(np.uint8)
    floor_ref = truth_ref + np.uint8(5)  # a specular floor of 5 levels in every frame
    floor_tex = truth_tex.copy()
    h, w = floor_tex.shape[:2]
    floor_tex[h // 2 :] += np.uint8(4)  # the floor on half the texture's rows
    truth = write_truth(
        tmp_path,
        truth_ref,
        truth_tex,
        diffuse_floor_reference=floor_ref,
        diffuse_floor_texture=floor_tex,
    )
    diffuse = (truth_ref + np.uint8(2)).astype(np.float32) / 255
    texture = translate(truth_tex.astype(np.float32) / 255, 2.0, 0.0)
    details = {}
    result = m.compute_metrics(
        truth=truth,
        diffuse=diffuse,
        texture=texture,
        corners=np.roll(QUAD, -1, axis=0) + [0.0, 1.0],
        reference_frame=reference.astype(np.float32) / 255,
        details=details,
    )
    assert tuple(result) == m.METRIC_KEYS
    assert result["diffuse_mse"] == pytest.approx(4.0, rel=1e-4)
    assert result["diffuse_psnr"] == pytest.approx(m.psnr(4.0), rel=1e-4)
    assert 0.9 < result["diffuse_ssim"] < 1.0
    assert result["corner_error_px"] == pytest.approx(1.0)
    assert details["corner_shift"] == 1
    assert result["highlight_pixels"] == disc.sum()
    assert result["highlight_residual_reference"] == pytest.approx(40.0, abs=1e-3)
    assert result["highlight_residual"] == pytest.approx(2.0, abs=1e-3)
    assert result["floor_mse"] == pytest.approx(25.0, rel=1e-4)
    assert result["diffuse_mse_floor"] == pytest.approx(9.0, rel=1e-4)  # 2 levels up, 5 owed
    inner = m.interior_mask(floor_tex.shape)
    assert result["texture_floor_mse"] == pytest.approx(
        16.0 * inner[h // 2 :].sum() / inner.sum(), rel=1e-6
    )
    assert result["texture_mse"] > 10 * result["texture_mse_aligned"]
    assert result["texture_mse_aligned"] < 0.5
    assert result["texture_psnr"] == pytest.approx(m.psnr(result["texture_mse"]))
    assert details["texture_alignment"]["converged"] is True
    assert "skipped" not in details
    json.loads(json.dumps(result))
    assert all(type(v) is float for k, v in result.items() if k != "highlight_pixels")
    assert type(result["highlight_pixels"]) is int


def test_compute_metrics_skips_what_it_cannot(tmp_path):
    truth_tex = np.rint(smooth_texture(60, 80) * 255).astype(np.uint8)
    truth = write_truth(tmp_path, diffuse_texture=truth_tex, corners=None)
    details = {}
    result = m.compute_metrics(
        truth=truth,
        texture=truth_tex,
        corners=QUAD,
        diffuse=np.zeros((140, 200, 3), np.float32),
        details=details,
    )
    assert set(result) == {"texture_mse", "texture_mse_aligned", "texture_psnr", "texture_ssim"}
    assert result["texture_mse"] < 1e-9 and result["texture_psnr"] == m.PSNR_CAP_DB
    assert details["skipped"]["corner_error_px"] == "truth has no material_corners"
    assert details["skipped"]["diffuse_mse"] == "truth has no diffuse_reference"
    assert m.compute_metrics(truth=None, texture=truth_tex) == {}


def test_compute_metrics_skips_a_diffuse_of_the_wrong_size(tmp_path):
    truth_ref, reference, _ = painted_highlight()
    truth = write_truth(tmp_path, diffuse_reference=truth_ref)
    details = {}
    result = m.compute_metrics(
        truth=truth,
        diffuse=np.zeros((10, 10, 3), np.float32),
        reference_frame=reference,
        details=details,
    )
    assert set(result) == {"highlight_pixels", "highlight_residual_reference"}
    assert "(10, 10, 3)" in details["skipped"]["diffuse_mse"]
    assert details["skipped"]["floor_mse"] == "truth has no diffuse_floor_reference"


@pytest.mark.parametrize(
    "quad",
    [
        [[30.3, 20.7], [150.2, 25.1], [140.8, 100.4], [35.6, 95.9]],  # inside, off-centre
        [[-4.0, 50.2], [90.5, 48.0], [95.1, 119.6], [-2.2, 125.0]],  # cut by two borders
    ],
)
def test_compute_metrics_scores_a_window_like_the_whole_frame(tmp_path, quad):
    """compute_metrics scores a window round the true quad (sample_window); every image-space
    figure must equal the whole-frame function's, to the last bit."""
    rng = np.random.default_rng(5)
    truth_ref = rng.integers(40, 200, (128, 176, 3), dtype=np.uint8)
    floor_ref = np.clip(truth_ref.astype(int) + rng.integers(0, 6, truth_ref.shape), 0, 255)
    floor_ref = floor_ref.astype(np.uint8)
    reference = truth_ref.copy()
    reference[40:70, 60:110] += np.uint8(30)  # a highlight inside the quad
    diffuse = np.clip(truth_ref.astype(int) + rng.integers(-3, 4, truth_ref.shape), 0, 255)
    diffuse = diffuse.astype(np.uint8)
    truth = write_truth(tmp_path, truth_ref, corners=quad, diffuse_floor_reference=floor_ref)
    result = m.compute_metrics(truth=truth, diffuse=diffuse, reference_frame=reference)
    q = np.asarray(quad, float)
    truth_ref = truth.load_stored("diffuse_reference")  # as compute_metrics reads them
    floor_ref = truth.load_stored("diffuse_floor_reference")
    assert result["diffuse_mse"] == m.diffuse_mse(diffuse, truth_ref, q)
    assert result["diffuse_ssim"] == m.diffuse_ssim(diffuse, truth_ref, q)
    assert result["highlight_pixels"] == int(m.highlight_mask(truth_ref, reference, q).sum())
    assert result["highlight_residual"] == m.highlight_residual(diffuse, truth_ref, reference, q)
    assert result["floor_mse"] == m.diffuse_mse(floor_ref, truth_ref, q)
    assert result["diffuse_mse_floor"] == m.diffuse_mse(diffuse, floor_ref, q)
    window, moved = m.sample_window(truth_ref.shape, q)
    assert truth_ref[window].size < truth_ref.size
    np.testing.assert_array_equal(moved + [window[1].start, window[0].start], q)
