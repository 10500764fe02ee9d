"""compositor.robust_min: noise bias, blur from oblique frames, confidence, banding.

Synthetic captures written to tmp_path: a known linear diffuse image, frames = diffuse (warped
by known homographies) + a moving highlight + sensor noise (the simulator's model: variance
shot * x + read^2 in linear units, then sRGB and 8-bit rounding), with the noise model in
capture.yaml's metadata.sensor as the simulator writes it.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.plugins.composite.emg import emg_envelope
from difftex.plugins.composite.envelope import robust_envelope
from difftex.plugins.composite.exposure import linear_to_srgb, srgb_to_linear
from difftex.plugins.composite.jacobian import warp_resolution, warp_resolution_f32
from difftex.plugins.composite.minimum import MinCompositor
from difftex.plugins.composite.noise_model import (
    NoiseModel,
    estimate_noise,
    nanmedian_of_columns,
    sensor_noise,
)
from difftex.plugins.composite.robust import RobustMinCompositor
from difftex.stage import StageContext

W, H = 96, 72
READ, SHOT = 0.004, 0.0004  # about 2.5 levels of noise at mid grey


def sensor_block(read=READ, shot=SHOT):
    return {
        "model": "test",
        "exposure": 1.0,
        "read_noise": read,
        "shot_noise": shot,
        "gain": shot,
        "white_level": 1.0,
        "black_level": 0.0,
        "bit_depth": 8,
        "tone_curve": "srgb",
        "jpeg_quality": None,
        "vignetting": 0.0,
    }


def record(linear, rng, read=READ, shot=SHOT):
    """Linear BGR -> 8-bit BGR through the simulator's sensor model."""
    x = linear + np.sqrt(shot * np.clip(linear, 0, None) + read**2) * rng.standard_normal(
        linear.shape
    )
    return np.clip(np.rint(linear_to_srgb(np.clip(x, 0, 1)) * 255), 0, 255).astype(np.uint8)


def write_capture(root, frames, metadata=None):
    (root / "frames").mkdir(parents=True)
    entries = []
    for i, img in enumerate(frames):
        cv2.imwrite(str(root / "frames" / f"{i:04d}.png"), img)
        entries.append({"image": f"frames/{i:04d}.png"})
    doc = {"difftex_capture": 1, "reference": 0, "frames": entries}
    if metadata is not None:
        doc["metadata"] = metadata
    (root / "capture.yaml").write_text(yaml.safe_dump(doc))
    return open_capture(root)


def textured_diffuse(rng, width=W, height=H, fine=False):
    """Linear BGR diffuse in [0.05, 0.45]: smooth blotches, or fine random texture."""
    if fine:
        base = rng.random((height, width, 3))
        base = cv2.GaussianBlur(base.astype(np.float32), (0, 0), 0.7)
    else:
        base = cv2.resize(
            rng.random((6, 8, 3)).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC
        )
    base = (base - base.min()) / (base.max() - base.min())
    return (0.05 + 0.4 * base).astype(np.float32)


def blob(cx, cy, radius, amplitude, width=W, height=H):
    ys, xs = np.mgrid[0:height, 0:width]
    g = amplitude * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * radius**2))
    return g[..., None].astype(np.float32) * np.ones(3, np.float32)


def run_stage(cls, capture, homographies=None, **params):
    n = len(capture.frames)
    homographies = homographies or {i: np.eye(3) for i in range(n)}
    alignment = Alignment(homographies=homographies)
    scores = Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n)))
    ctx = StageContext("composite", cls.defaults() | params, seed=0)
    out = cls().run(ctx, capture=capture, alignment=alignment, scores=scores)
    return out, ctx.record


def levels_error(image, truth_linear, mask=None):
    """(mse, mean error) on the 8-bit scale against the encoded truth."""
    truth = np.rint(linear_to_srgb(truth_linear) * 255)
    err = np.rint(np.clip(image, 0, 1) * 255) - truth
    if mask is not None:
        err = err[mask]
    return float(np.mean(err**2)), float(np.mean(err))


@pytest.fixture(scope="module")
def highlight_capture(tmp_path_factory):
    """8 aligned frames, each with a strong highlight somewhere else, sensor block given."""
    rng = np.random.default_rng(1)
    diffuse = textured_diffuse(rng)
    frames = []
    for k in range(8):
        cx, cy = 10 + 11 * k, 12 + 6 * (k % 4)
        frames.append(record(diffuse + blob(cx, cy, 7, 0.5), rng))
    root = tmp_path_factory.mktemp("highlights") / "capture"
    return write_capture(root, frames, {"sensor": sensor_block()}), diffuse


def test_noise_bias_removed(highlight_capture):
    """The minimum of 8 noisy samples sits ~1.4 sigma (~3.6 levels) below the truth; the
    robust envelope averages the samples consistent with the lowest (measured: bias -0.6
    levels with the default glare prior, which leans towards the minimum on purpose; MSE
    2.7 against 16.8; 3.1 with lean_sigma_px 0; with the glare measured on the 8 px band
    alone, glare_fine_sigma_px 0, the blurred highlights inflate it: bias -2.0, MSE 10)."""
    capture, diffuse = highlight_capture
    plain, _ = run_stage(MinCompositor, capture)
    robust, rec = run_stage(RobustMinCompositor, capture)
    mse_min, bias_min = levels_error(plain["diffuse"].pixels, diffuse)
    mse_rob, bias_rob = levels_error(robust["diffuse"].pixels, diffuse)
    assert bias_min < -2.5
    assert abs(bias_rob) < 0.4 * abs(bias_min)
    assert mse_rob < 0.4 * mse_min
    assert rec["noise_model"]["source"] == "sensor"


def test_highlights_still_removed(highlight_capture):
    """Where the highlights were (+0.5 linear), the result is as clean as elsewhere."""
    capture, diffuse = highlight_capture
    robust, _ = run_stage(RobustMinCompositor, capture)
    reference = srgb_to_linear(capture.load(0))
    lit = (reference - diffuse).mean(axis=2) > 0.1
    assert lit.sum() > 50
    mse_lit, _ = levels_error(robust["diffuse"].pixels, diffuse, lit)
    assert mse_lit < 6.0


@pytest.mark.parametrize("method", ["emg", "two_band", "window", "agree"])
def test_every_method_beats_the_minimum_on_noise(highlight_capture, method):
    capture, diffuse = highlight_capture
    plain, _ = run_stage(MinCompositor, capture)
    robust, _ = run_stage(RobustMinCompositor, capture, method=method)
    assert (
        levels_error(robust["diffuse"].pixels, diffuse)[0]
        < 0.6 * levels_error(plain["diffuse"].pixels, diffuse)[0]
    )


def test_agree_unbiased_where_the_minimum_is_not(highlight_capture):
    """``method: agree``: the mean of the samples within a symmetric 2-sd window seeded by the
    lowest: no lean below the data (measured: bias +0.14 levels, MSE 1.6, against -3.6 and
    16.8 for the minimum and -0.59, 2.7 for emg), and the highlights (+0.5 linear) stay out."""
    capture, diffuse = highlight_capture
    plain, _ = run_stage(MinCompositor, capture)
    agree, rec = run_stage(RobustMinCompositor, capture, method="agree", k=2.0, iterations=3)
    mse_min, bias_min = levels_error(plain["diffuse"].pixels, diffuse)
    mse, bias = levels_error(agree["diffuse"].pixels, diffuse)
    assert bias_min < -2.5
    assert abs(bias) < 0.5
    assert mse < 0.2 * mse_min
    reference = srgb_to_linear(capture.load(0))
    lit = (reference - diffuse).mean(axis=2) > 0.1
    assert levels_error(agree["diffuse"].pixels, diffuse, lit)[0] < 6.0
    assert rec["method"] == "agree" and rec["agreeing_frames_median"] >= 6


def test_warp_kernel_reaches_the_band_loader(highlight_capture):
    """``kernel`` is the warp onto the reference: on half-pixel shifts lanczos and bilinear
    give different composites (bilinear averages neighbours: measured 0.21 levels apart on
    average; a kernel that never reached the loader would give 0)."""
    capture, _ = highlight_capture
    n = len(capture.frames)
    shifts = {i: np.array([[1, 0, 0.5 * (i % 2)], [0, 1, 0], [0, 0, 1.0]]) for i in range(n)}
    bil, rec_b = run_stage(RobustMinCompositor, capture, shifts, method="agree")
    lan, rec_l = run_stage(RobustMinCompositor, capture, shifts, method="agree", kernel="lanczos")
    assert rec_b["warp_kernel"] == "bilinear" and rec_l["warp_kernel"] == "lanczos"
    inner = (slice(8, -8), slice(8, -8))
    diff = np.abs(bil["diffuse"].pixels[inner] - lan["diffuse"].pixels[inner]) * 255
    assert diff.mean() > 0.05


def test_noise_estimated_from_data_matches_the_sensor(highlight_capture):
    capture, _ = highlight_capture
    model = sensor_noise(capture.metadata, 8, NoiseModel(0, 0, 0).tone)
    stack = np.stack([srgb_to_linear(capture.load(i)) for i in range(len(capture.frames))])
    valid = np.ones(stack.shape[:3], bool)
    measured = estimate_noise(stack, valid, model.tone, 8)
    x = np.array([0.05, 0.15, 0.3], np.float32)
    ratio = np.sqrt(measured.variance(x) / model.variance(x))
    assert np.all((ratio > 0.7) & (ratio < 1.5)), ratio
    robust, rec = run_stage(RobustMinCompositor, capture, noise="data")
    assert rec["noise_model"]["source"] == "data"


@pytest.mark.parametrize("frames", [1, 2, 3, 4, 7, 30])
def test_nanmedian_of_columns_is_numpy_s_nanmedian_bit_for_bit(frames):
    """The noise estimate's medians read off one sort equal np.nanmedian's (masked) ones to
    the last bit, for odd and even counts and columns without a number."""
    rng = np.random.default_rng(frames)
    valid = rng.random((frames, 400)) < 0.7
    valid[:, :5] = False
    data = np.where(
        valid[..., None], rng.standard_normal((frames, 400, 3)).astype(np.float32), np.nan
    )
    count = np.broadcast_to(valid.sum(axis=0)[:, None], (400, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy's all-NaN columns
        expected = np.nanmedian(data, axis=0)
    got = nanmedian_of_columns(data, count)
    assert got.dtype == expected.dtype == np.float32
    assert np.array_equal(got, expected, equal_nan=True)
    assert np.isnan(got[:5]).all() and np.isfinite(got[5:][count[5:] > 0]).all()


def oblique(image, H_frame_to_ref, squeeze):
    """What a frame whose homography is ``H_frame_to_ref`` records of the reference-space
    ``image``: the sensor integrates over the (1 / squeeze) reference pixels one frame pixel
    covers along x (box blur), then samples."""
    box = max(1, int(round(1 / squeeze)))
    blurred = cv2.blur(image, (box, 1)) if box > 1 else image
    return cv2.warpPerspective(
        blurred,
        np.linalg.inv(H_frame_to_ref),
        (W, H),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def test_blur_from_oblique_frames(tmp_path):
    """Fine texture; two sharp frames (each with a highlight elsewhere) and five frames seen at
    a grazing angle (x squeezed 3x: warped back they are blurred), no highlight. The minimum
    keeps the blurred frames' darker values on every bright texel; weighting samples by the
    warp's resolution keeps the detail: the remedy about halves the error (measured: MSE 37.6
    weighted, 66 unweighted, 69 for the minimum; before the glare scale was measured on two
    bands the unweighted envelope read 74)."""
    rng = np.random.default_rng(2)
    diffuse = textured_diffuse(rng, fine=True)
    squeeze = 1 / 3
    S = np.array([[1 / squeeze, 0, -(1 / squeeze - 1) * (W - 1) / 2], [0, 1, 0], [0, 0, 1.0]])
    frames = [
        record(diffuse + blob(25, 36, 9, 0.6), rng),
        record(diffuse + blob(70, 36, 9, 0.6), rng),
    ]
    homographies = {0: np.eye(3), 1: np.eye(3)}
    for k in range(5):
        shift = np.array([[1, 0, 0], [0, 1, 0.2 * k], [0, 0, 1.0]])
        Hk = shift @ S
        frames.append(record(oblique(diffuse, Hk, squeeze), rng, read=READ / 2, shot=SHOT / 2))
        homographies[2 + k] = Hk
    capture = write_capture(tmp_path / "capture", frames, {"sensor": sensor_block()})
    inner = np.zeros((H, W), bool)
    inner[6:-6, 20:-20] = True
    plain, _ = run_stage(MinCompositor, capture, homographies)
    weighted, _ = run_stage(RobustMinCompositor, capture, homographies)
    unweighted, _ = run_stage(RobustMinCompositor, capture, homographies, resolution_power=0.0)
    mse_min = levels_error(plain["diffuse"].pixels, diffuse, inner)[0]
    mse_weighted = levels_error(weighted["diffuse"].pixels, diffuse, inner)[0]
    mse_unweighted = levels_error(unweighted["diffuse"].pixels, diffuse, inner)[0]
    assert mse_weighted < 0.6 * mse_unweighted
    assert mse_weighted < 0.55 * mse_min


def test_warp_resolution():
    """Frame pixels per reference pixel along the worst direction."""
    closer = np.diag([0.5, 0.5, 1.0])  # frame twice as large: 2 frame px per ref px
    squeezed = np.diag([1.0, 3.0, 1.0])  # frame y squeezed 3x
    assert np.allclose(warp_resolution(closer, 8, (0, 4)), 2.0, atol=1e-5)
    assert np.allclose(warp_resolution(squeezed, 8, (0, 4)), 1 / 3, atol=1e-5)


def test_warp_resolution_f32_is_the_reference_within_float_rounding():
    """The band loader's float32 form against the float64 reference, on grazing and
    projective homographies (anisotropy up to 20x, where (frob - disc) / 2 cancels)."""
    rng = np.random.default_rng(3)
    cases = [np.diag([1.0, 20.0, 1.0]), np.diag([0.5, 0.5, 1.0])]
    cases += [
        np.eye(3) + rng.normal(0, [[0.3, 0.3, 40], [0.3, 0.3, 40], [4e-4, 4e-4, 0]])
        for _ in range(6)
    ]
    for H in cases:
        ref = warp_resolution(H, 320, (37, 101))
        fast = warp_resolution_f32(H, 320, (37, 101))
        assert fast.dtype == np.float32 and fast.shape == ref.shape
        assert np.abs(fast - ref).max() <= 1e-5 * max(1.0, ref.max())
    assert np.allclose(warp_resolution_f32(np.diag([1.0, 3.0, 1.0]), 8, (0, 4)), 1 / 3, atol=1e-6)


def test_lone_dark_sample_is_not_the_seed():
    """min_support=2: one sample 10 sigma below four consistent ones is passed over."""
    stack = np.full((5, 1, 1, 1), 0.2, np.float32) + np.float32(0.001) * np.arange(5).reshape(
        5, 1, 1, 1
    )
    stack[2] = 0.1
    valid = np.ones((5, 1, 1), bool)

    def variance(mu):
        return np.full((5,) + mu.shape, 0.01**2, np.float32)

    value, window = robust_envelope(stack, valid, variance, min_support=2)
    assert abs(float(value[0, 0, 0]) - 0.202) < 0.002
    assert not window[2].any()
    value1, _ = robust_envelope(stack, valid, variance, min_support=1)
    assert float(value1[0, 0, 0]) < 0.11


def test_emg_is_unbiased_without_glare_and_low_with_glare():
    """No glare: the mean. Exponential glare 5x the noise: far below the mean, close to the
    truth."""
    rng = np.random.default_rng(3)
    n, pixels = 10, 4000
    sigma = 0.01
    noise = rng.normal(0, sigma, (n, pixels, 1, 1)).astype(np.float32)
    valid = np.ones((n, pixels, 1), bool)
    sig = np.full((n, pixels, 1, 1), sigma, np.float32)
    start = (0.3 + noise).min(axis=0)
    clean = emg_envelope(0.3 + noise, valid, sig, np.zeros((pixels, 1, 1)), start)
    assert abs(float(clean.mean()) - 0.3) < 0.001
    glare = rng.exponential(5 * sigma, (n, pixels, 1, 1)).astype(np.float32)
    stack = 0.3 + noise + glare
    lit = emg_envelope(stack, valid, sig, np.full((pixels, 1, 1), 5 * sigma), stack.min(axis=0))
    assert float(stack.mean()) - 0.3 > 0.04
    assert abs(float(lit.mean()) - 0.3) < 0.006


def test_confidence_flags_pixels_never_seen_clean(tmp_path):
    """A patch that every frame sees under a highlight of a different strength: no two frames
    agree there, so it is flagged; elsewhere nearly everything is confirmed."""
    rng = np.random.default_rng(4)
    diffuse = textured_diffuse(rng)
    patch = np.zeros((H, W), bool)
    patch[25:45, 35:60] = True
    frames = []
    for k in range(6):
        lit = diffuse + (0.05 + 0.06 * k) * patch[..., None]
        frames.append(record(lit + blob(10 + 15 * k, 60, 5, 0.4), rng))
    capture = write_capture(tmp_path / "capture", frames, {"sensor": sensor_block()})
    out, rec = run_stage(RobustMinCompositor, capture)
    confidence = out["confidence"].pixels
    assert confidence.shape == (H, W, 3)
    assert 0.0 <= confidence.min() and confidence.max() <= 1.0
    agree = confidence[..., 0] * 6
    flagged = agree < 2 - 1e-6
    assert flagged[patch].mean() > 0.8
    assert flagged[~patch].mean() < 0.1
    assert 0 < rec["unconfirmed_fraction"] < 0.2
    assert 0.5 < rec["confidence_mean"] <= 1.0


def test_bands_give_the_same_result(highlight_capture, monkeypatch):
    """A memory budget that forces several bands of rows (with their halo) changes nothing."""
    from difftex.plugins.composite import bands as robust_compositor

    capture, _ = highlight_capture
    whole, rec1 = run_stage(RobustMinCompositor, capture)
    # 16 MB holds the whole 72-row stack; count each sample as 5000 bytes to get ~30-row bands
    monkeypatch.setattr(robust_compositor, "TEMPORARIES", 5000 // 4)
    banded, rec2 = run_stage(RobustMinCompositor, capture, memory_mb=16.0)
    assert rec1["bands"] == 1 and rec2["bands"] > 1
    # each frame decoded once all the same (the reference is the stage's own copy): the
    # bands read its rows back from the spill
    assert rec2["frame_decodes"] == rec1["frame_decodes"] == len(rec1["frames_used"]) - 1
    assert np.abs(banded["diffuse"].pixels - whole["diffuse"].pixels).max() < 1e-5


def test_memory_mb_changes_no_result_with_the_data_noise_estimate(highlight_capture, monkeypatch):
    """The data noise estimate reads a fixed number of rows (NOISE_MEMORY_MB's band), in chunks
    of the stack's band: two memory bounds give the same noise model and the same diffuse."""
    from difftex.plugins.composite import bands, robust

    capture, _ = highlight_capture
    # each sample counted as 2000 bytes: 16 MB make bands of a few rows, 1024 MB one band; the
    # noise estimate takes the 16 middle rows of NOISE_MEMORY_MB 16 either way
    monkeypatch.setattr(bands, "TEMPORARIES", 2000 // 4)
    monkeypatch.setattr(robust, "NOISE_MEMORY_MB", 16.0)
    small, rec_small = run_stage(RobustMinCompositor, capture, noise="data", memory_mb=16.0)
    large, rec_large = run_stage(RobustMinCompositor, capture, noise="data", memory_mb=1024.0)
    assert rec_small["bands"] > 1 == rec_large["bands"]
    assert rec_small["noise_model"] == rec_large["noise_model"]
    assert rec_small["noise_model"]["source"] == "data"
    assert np.abs(small["diffuse"].pixels - large["diffuse"].pixels).max() < 1e-5


def test_one_band_decodes_each_frame_once_however_often_it_is_read(highlight_capture):
    """The data noise estimate reads every frame before the band does: with one band the frames
    are decoded once and kept."""
    capture, _ = highlight_capture
    _, record = run_stage(RobustMinCompositor, capture, noise="data")
    assert record["bands"] == 1
    assert record["frame_decodes"] == len(record["frames_used"]) - 1


def test_bands_without_the_spill_decode_again_and_give_the_same_result(
    highlight_capture, monkeypatch
):
    """A spill that cannot be written (disk full) falls back to decoding each frame for each
    band: more decodes, the same diffuse."""
    from difftex.plugins.composite import bands

    capture, _ = highlight_capture
    monkeypatch.setattr(bands, "TEMPORARIES", 5000 // 4)
    spilled, rec1 = run_stage(RobustMinCompositor, capture, memory_mb=16.0)

    def disk_full(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bands.os, "pwrite", disk_full)
    decoded, rec2 = run_stage(RobustMinCompositor, capture, memory_mb=16.0)
    assert rec2["bands"] == rec1["bands"] > 1
    assert rec2["frame_decodes"] > rec1["frame_decodes"]
    np.testing.assert_array_equal(decoded["diffuse"].pixels, spilled["diffuse"].pixels)


def test_vignetting_undone_diffuse_keeps_the_reference_s_and_diffuse_flat_is_flat(tmp_path):
    """Frames with 30 % vignetting, shifted so each texel lies at another image radius in each:
    ``diffuse`` matches the truth as the reference camera records it (its vignette),
    ``diffuse_flat`` the flat truth (diffuse_texture's contract), the minimum neither."""
    from difftex.plugins.composite.exposure import vignette_at

    rng = np.random.default_rng(5)
    strength = 0.3
    diffuse = textured_diffuse(rng)
    ys, xs = np.mgrid[0:H, 0:W]
    v = vignette_at(xs, ys, W, H, strength)[..., None]
    shifts = [(0, 0), (9, 0), (-9, 0), (0, 7), (0, -7), (8, 6), (-8, -6), (8, -6)]
    frames, homographies = [], {}
    for k, (dx, dy) in enumerate(shifts):
        # frame pixel q shows reference pixel q + (dx, dy)
        moved = cv2.warpAffine(
            diffuse,
            np.float32([[1, 0, dx], [0, 1, dy]]),
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        frames.append(record(moved * v, rng))
        homographies[k] = np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1]])
    block = sensor_block() | {"vignetting": strength}
    capture = write_capture(tmp_path / "cap", frames, {"sensor": block})
    out, rec = run_stage(RobustMinCompositor, capture, homographies)
    inner = np.zeros((H, W), bool)
    inner[10:-10, 12:-12] = True
    mse_ref, _ = levels_error(out["diffuse"].pixels, diffuse * v, inner)
    mse_flat, _ = levels_error(out["diffuse_flat"].pixels, diffuse, inner)
    cross, bias = levels_error(out["diffuse_flat"].pixels, diffuse * v, inner)
    assert rec["vignetting_undone"] == strength
    assert out["diffuse"].info["vignetting"] == "reference"
    assert out["diffuse_flat"].info["vignetting"] == "none"
    assert mse_ref < 4.0 and mse_flat < 4.0, (mse_ref, mse_flat)
    assert cross > 10 and bias > 2  # the flat image is brighter off-centre
    plain, _ = run_stage(MinCompositor, capture, homographies)
    assert levels_error(plain["diffuse"].pixels, diffuse * v, inner)[0] > 3 * mse_ref
    same, _ = run_stage(RobustMinCompositor, capture, homographies, vignetting_output="none")
    assert np.array_equal(same["diffuse"].pixels, same["diffuse_flat"].pixels)
    assert levels_error(same["diffuse"].pixels, diffuse, inner)[0] < 4.0


def test_split_lean_keeps_the_smooth_offset_and_drops_the_noise():
    """``split_lean``: a leaning estimate = detail + a smooth offset + fine noise; the split
    gives back detail + offset (the noise is gone), and is the identity when they agree."""
    from difftex.plugins.composite.emg import split_lean

    rng = np.random.default_rng(7)
    detail = textured_diffuse(rng, fine=True)
    ys, xs = np.mgrid[0:H, 0:W]
    offset = (-0.01 - 0.004 * np.sin(xs / 30.0))[..., None].astype(np.float32) * np.ones(3)
    leaning = detail + offset + rng.normal(0, 0.01, detail.shape).astype(np.float32)
    covered = np.ones((H, W), bool)
    out = split_lean(detail, leaning, covered, 6.0)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(out - (detail + offset))[inner].std() < 0.0015  # noise sd 0.01 in
    assert abs(float((out - detail)[inner].mean()) - float(offset[inner].mean())) < 5e-4
    assert np.allclose(split_lean(detail, detail, covered, 6.0), detail, atol=1e-6)


@pytest.fixture(scope="module")
def glare_floor_capture(tmp_path_factory):
    """12 aligned frames of a fine texture, strong noise, a moving highlight each and a smooth
    glare that every frame carries (a coat reflecting its surroundings: +0.01 to +0.03
    linear): the case where the leaning envelope's offset helps and its noise hurts."""
    rng = np.random.default_rng(8)
    diffuse = textured_diffuse(rng, fine=True)
    ys, xs = np.mgrid[0:H, 0:W]
    frames = []
    read, shot = 4 * READ, 4 * SHOT
    for k in range(12):
        floor = (0.01 + 0.02 * rng.random()) * (1 + 0.3 * np.cos(xs / 40.0 + k))
        lit = diffuse + floor[..., None].astype(np.float32) + blob(8 + 8 * k, 36, 6, 0.4)
        frames.append(record(lit, rng, read=read, shot=shot))
    root = tmp_path_factory.mktemp("floor") / "capture"
    block = sensor_block(read=read, shot=shot)
    return write_capture(root, frames, {"sensor": block}), diffuse


def test_split_lean_cuts_the_noise_of_the_leaning_envelope(glare_floor_capture):
    """lean_sigma_px = 0 (the leaning envelope alone) keeps each pixel's lowest noise draws;
    with the split the detail comes from the measured-glare envelope: the error drops at about
    the same mean offset (measured: MSE 9.6 -> 7.2 levels^2)."""
    capture, diffuse = glare_floor_capture
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True
    split, _ = run_stage(RobustMinCompositor, capture)
    leaning, _ = run_stage(RobustMinCompositor, capture, lean_sigma_px=0.0)
    mse_split, bias_split = levels_error(split["diffuse"].pixels, diffuse, inner)
    mse_lean, bias_lean = levels_error(leaning["diffuse"].pixels, diffuse, inner)
    assert mse_split < 0.85 * mse_lean, (mse_split, mse_lean)
    assert abs(bias_split - bias_lean) < 0.5, (bias_split, bias_lean)


@pytest.fixture(scope="module")
def no_glare_fine_capture(tmp_path_factory):
    """The mirror scene's case: a fine texture under no glare at all, 16 frames, each 0.1-0.3 px
    off (what sub-pixel alignment leaves) and half of them softened as an oblique frame is
    (Gaussian 0.8 px): the frames differ only by noise, blur and misalignment."""
    rng = np.random.default_rng(11)
    diffuse = textured_diffuse(rng, fine=True)
    frames = []
    for k in range(16):
        angle = rng.uniform(0, 2 * np.pi)
        shift = 0.0 if k == 0 else rng.uniform(0.1, 0.3)
        M = np.array([[1, 0, shift * np.cos(angle)], [0, 1, shift * np.sin(angle)]])
        img = cv2.warpAffine(
            diffuse, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        if k % 2:
            img = cv2.GaussianBlur(img, (0, 0), 0.8)
        frames.append(record(img, rng))
    root = tmp_path_factory.mktemp("noglare") / "capture"
    return write_capture(root, frames, {"sensor": sensor_block()}), diffuse


def test_texture_spread_is_not_read_as_glare(no_glare_fine_capture):
    """Without any glare the envelope must not lean below the truth: on fine texture a 2 px
    band spreads by more than its noise when frames are blurred or 0.1 px off, and with the
    glare scale measured there alone (the former default) that spread leans the estimate
    down; the 8 px band does not see it (measured: bias +0.08 levels against -2.05 with the
    2 px band alone and 0.75 of the noise excess; the MSE, 29 against 31, is mostly the blurred
    frames' lost detail, which resolution weights cannot see here: every homography is the
    identity)."""
    capture, diffuse = no_glare_fine_capture
    inner = np.zeros((H, W), bool)
    inner[12:-12, 12:-12] = True
    new, rec = run_stage(RobustMinCompositor, capture)
    old, _ = run_stage(
        RobustMinCompositor,
        capture,
        glare_sigma_px=2.0,
        glare_fine_sigma_px=0.0,
        noise_excess_weight=0.75,
    )
    mse_new, bias_new = levels_error(new["diffuse"].pixels, diffuse, inner)
    mse_old, bias_old = levels_error(old["diffuse"].pixels, diffuse, inner)
    assert bias_old < -1.0
    assert abs(bias_new) < 0.2 * abs(bias_old)
    assert mse_new < mse_old


def test_sorted_median_excess_is_the_nanmedian_of_the_others():
    """The glare map reads the median off the sorted stack instead of a second nanmedian pass:
    the same numbers, with 0 where fewer than two samples are valid."""
    from difftex.plugins.composite.emg import sorted_median_excess

    rng = np.random.default_rng(3)
    values = rng.random((9, 6, 7, 3)).astype(np.float32)
    valid = rng.random((9, 6, 7)) > 0.4
    valid[:, 0, 0] = False
    valid[:, 0, 1] = False
    valid[4, 0, 1] = True  # one sample only
    ordered = np.sort(np.where(valid[..., None], values, np.float32(np.inf)), axis=0)
    got = sorted_median_excess(ordered, valid.sum(axis=0))
    for y in range(6):
        for x in range(7):
            v = values[valid[:, y, x], y, x]
            if len(v) < 2:
                assert np.all(got[y, x] == 0)
                continue
            v = np.sort(v, axis=0)
            np.testing.assert_allclose(got[y, x], np.median(v[1:] - v[0], axis=0), atol=1e-6)


def test_band_glare_with_one_sd_map_shared_by_every_frame():
    """With unit gains every frame has the same noise sd (a broadcast view): the glare scale
    computed from it is the one from the same values written out per frame."""
    from difftex.plugins.composite.emg import band_glare, noise_sd

    rng = np.random.default_rng(4)
    n, h, w = 9, 40, 50
    glare = 0.05 * rng.exponential(1.0, (n, 1, 1, 3))  # smooth: each frame its own offset
    stack = (0.3 + glare + 0.004 * rng.standard_normal((n, h, w, 3))).astype(np.float32)
    valid = np.ones((n, h, w), bool)
    valid[2, :12, :15] = valid[5, 30:, 20:] = False  # data edges
    res = rng.uniform(0.2, 1.0, (n, h, w)).astype(np.float32)
    variance = np.broadcast_to(rng.uniform(1e-5, 4e-5, (h, w, 3)).astype(np.float32), stack.shape)
    sigma = noise_sd(variance)
    assert sigma.strides[0] == 0 and np.array_equal(sigma[3], np.sqrt(variance[0]))
    for band in (2.0, 8.0):
        shared, defined = band_glare(stack, valid, sigma, res, band, 1.0)
        written, defined_w = band_glare(stack, valid, np.ascontiguousarray(sigma), res, band, 1.0)
        assert np.array_equal(defined, defined_w)
        assert np.allclose(shared, written, rtol=1e-6, atol=1e-9)
        assert shared.max() > 0.01  # the glare was measured, not zero everywhere


@pytest.fixture(scope="module")
def sample_on_background(tmp_path_factory):
    """8 aligned 240x180 frames of a textured 64x48 sample on a plain dark background, a
    highlight moving over the sample."""
    rng = np.random.default_rng(7)
    width, height = 240, 180
    diffuse = np.full((height, width, 3), 0.03, np.float32)
    diffuse[66:114, 88:152] = textured_diffuse(rng, 64, 48)
    frames = [
        record(diffuse + blob(90 + 9 * k, 70 + 5 * (k % 4), 8, 0.5, width, height), rng)
        for k in range(8)
    ]
    root = tmp_path_factory.mktemp("sample-window") / "capture"
    return write_capture(root, frames, {"sensor": sensor_block()}), diffuse


def test_region_sample_solves_the_envelope_on_the_sample_s_box_only(sample_on_background):
    """Inside the sample's box (with its margin) the result is region: all's (the halo makes
    the box's low bands the whole image's); outside it is the mean of the samples within 4 sd
    of the lowest: the envelope's level on a background without glare, not the minimum's."""
    capture, diffuse = sample_on_background
    whole, rec_all = run_stage(RobustMinCompositor, capture)
    boxed, rec = run_stage(RobustMinCompositor, capture, region="sample")
    x0, y0, x1, y1 = rec["region"]["window"]
    assert x0 <= 88 and y0 <= 66 and x1 >= 152 and y1 >= 114, rec["region"]
    assert rec["region"]["fraction"] < 0.4 and rec_all["region"]["fraction"] == 1.0
    inside = (slice(y0, y1), slice(x0, x1))
    a, b = whole["diffuse"].pixels, boxed["diffuse"].pixels
    assert np.abs(a[inside] - b[inside]).max() < 1e-5
    outside = np.ones(a.shape[:2], bool)
    outside[inside] = False
    assert boxed["diffuse"].valid.all()
    frames = np.stack([capture.load(i) for i in range(len(capture.frames))])
    mse_min, bias_min = levels_error(frames.min(axis=0), diffuse, outside)
    mse_out, bias_out = levels_error(b, diffuse, outside)
    _, bias_all = levels_error(a, diffuse, outside)
    assert bias_min < -1.0 and abs(bias_out - bias_all) < 0.3 and mse_out < 0.5 * mse_min
    confidence = boxed["confidence"].pixels[..., 0]
    assert confidence[outside].mean() > 0.7 and confidence[inside].mean() > 0.3
    sample = np.zeros(a.shape[:2], bool)
    sample[66:114, 88:152] = True
    assert (
        levels_error(b, diffuse, sample)[0] < levels_error(frames.min(axis=0), diffuse, sample)[0]
    )


@pytest.mark.parametrize("memory_mb", [1024.0, 16.0])
def test_the_background_fill_skips_the_envelope_s_box_and_is_unchanged_around_it(
    sample_on_background, memory_mb, monkeypatch
):
    """low_mean around a skipped box gives the whole image's values there (per pixel; the
    frames warped part by part, kept whole or read back from the spill), and 0 inside."""
    from difftex.plugins.composite import bands
    from difftex.plugins.composite.bands import BandLoader, around_box, plan_frames
    from difftex.plugins.composite.exposure import tone_curve_for
    from difftex.plugins.composite.noise_model import FrameNoise, capture_noise

    capture, _ = sample_on_background
    n = len(capture.frames)
    alignment = Alignment(homographies={i: np.eye(3) for i in range(n)})
    alignment.homographies[3] = np.array([[1.0, 0.02, 3.5], [-0.01, 1.0, -2.25], [0, 0, 1.0]])
    tone = tone_curve_for(capture.metadata, capture.bit_depth, "auto")
    reference = tone.to_linear(capture.load(capture.reference))
    plans = plan_frames(capture, alignment, list(range(n)), reference, {})
    keep = memory_mb > 100
    if not keep:
        monkeypatch.setattr(bands, "TEMPORARIES", 5000 // 4)
    loader = BandLoader(capture, plans, tone, 0.0, keep_frames=keep)
    model = capture_noise(capture, loader.band, tone, "sensor", 1.0, capture.height, lambda m: 0)
    noise = FrameNoise(model, np.array([p.gain for p in plans]))
    whole = loader.low_mean(noise, 4.0)
    box = (70, 50, 170, 130)
    part = loader.low_mean(noise, 4.0, box)
    loader.close()
    inside = np.zeros(capture.height * capture.width, bool).reshape(capture.height, -1)
    inside[50:130, 70:170] = True
    for a, b in zip(whole, part):
        np.testing.assert_array_equal(a[~inside], b[~inside])
        assert not b[inside].any()
    assert around_box(240, 180, None) == [(0, 180, 0, 240)]
    assert around_box(240, 180, box) == [
        (0, 50, 0, 240),
        (130, 180, 0, 240),
        (50, 130, 0, 70),
        (50, 130, 170, 240),
    ]
    assert around_box(240, 180, (0, 0, 240, 180)) == []
    assert around_box(240, 180, (100, 100, 90, 120)) == [(0, 180, 0, 240)]


def test_a_frame_that_no_longer_decodes_is_left_out_with_a_warning(tmp_path):
    """Frames are checked in threads before the bands are stacked: one whose file is corrupt
    by then is skipped with its reason, the others composited, the reference first."""
    rng = np.random.default_rng(3)
    diffuse = textured_diffuse(rng)
    frames = [record(diffuse + blob(12 + 11 * k, 20, 7, 0.5), rng) for k in range(6)]
    capture = write_capture(tmp_path / "capture", frames, {"sensor": sensor_block()})
    (tmp_path / "capture" / "frames" / "0004.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    n = len(capture.frames)
    alignment = Alignment(homographies={i: np.eye(3) for i in range(n)})
    scores = Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n)))
    ctx = StageContext("composite", RobustMinCompositor.defaults(), seed=0)
    out = RobustMinCompositor().run(ctx, capture=capture, alignment=alignment, scores=scores)
    assert ctx.record["frames_used"] == [0, 1, 2, 3, 5]
    assert "4" in ctx.record["frames_skipped"]
    assert any("frame 4 not composited" in w for w in ctx.warnings)
    # the same as compositing the five good frames alone
    kept = [frames[i] for i in (0, 1, 2, 3, 5)]
    alone, _ = run_stage(
        RobustMinCompositor, write_capture(tmp_path / "five", kept, {"sensor": sensor_block()})
    )
    np.testing.assert_allclose(out["diffuse"].pixels, alone["diffuse"].pixels, atol=1e-6)


def test_the_vignetting_is_undone_in_bands_with_the_values_of_one_pass(
    highlight_capture, monkeypatch
):
    """BandLoader undoes each frame's vignetting in bands of rows (a 5 MP frame's inverse map
    is 240 MB of float64): the stack is bit for bit the one of a single pass."""
    from difftex.plugins.composite import bands
    from difftex.plugins.composite.exposure import ToneCurve

    capture, _ = highlight_capture
    H = np.array([[1.01, 0.02, -1.5], [-0.01, 0.99, 2.0], [1e-5, -2e-5, 1.0]])

    def stack(rows, vignetting=0.3):
        monkeypatch.setattr(bands, "FLATTEN_BAND_ROWS", rows)
        plans = [bands.FramePlan(i, np.eye(3) if i == 0 else H) for i in range(4)]
        loader = bands.BandLoader(capture, plans, ToneCurve("srgb"), vignetting, keep_frames=False)
        return loader.band(3, capture.height - 2, 1, capture.width)[0]

    banded, whole = stack(7), stack(10**6)
    assert np.array_equal(banded, whole)
    assert np.abs(whole - stack(7, vignetting=0.0)).max() > 0.003  # the vignetting was undone


def test_noise_fit_gives_each_channel_its_own_scale():
    """fit_noise on samples whose blue channel has twice the noise sd of green and red: the
    per-channel variance scale reads blue about 4x the others; a 1-D array of levels is not
    read as channels."""
    from difftex.plugins.composite.noise_model import column_spread, fit_noise

    rng = np.random.default_rng(3)
    level = rng.uniform(0.05, 0.6, (1, 4000, 1)) * np.ones((1, 1, 3))
    sd = np.array([0.02, 0.01, 0.01])
    stack = (level + sd * rng.standard_normal((12, 4000, 3))).astype(np.float32)
    valid = np.ones(stack.shape[:2], bool)
    med, mad = column_spread(stack, valid)
    tone = NoiseModel(0, 0, 0).tone
    model = fit_noise(med, mad, tone, 32, per_channel=True)
    scale = np.array(model.channel_scale)
    assert 3.0 < scale[0] / scale[1] < 5.3 and 0.8 < scale[2] / scale[1] < 1.25, scale
    x = np.full((2, 2, 3), 0.3, np.float32)
    per_channel = np.sqrt(model.variance(x)[0, 0])
    assert np.allclose(per_channel, sd, rtol=0.2), per_channel
    flat = model.variance(np.array([0.3, 0.3, 0.3], np.float32))
    assert np.allclose(flat, flat[0])  # levels, not channels
    assert model.info()["channel_scale"] == [round(float(c), 4) for c in scale]


def test_hashed_noise_is_the_same_draw_in_any_band():
    """lean_noise_stride's draws depend on (seed, row, column, frame, channel) only: a band of
    rows draws what the whole image draws there; they are standard normal and change with the
    seed."""
    from difftex.plugins.composite.lean_noise import hashed_normal

    rows, cols = np.arange(0, 400, 4), np.arange(0, 300, 4)
    whole = hashed_normal(7, rows, cols, 6, 3)
    assert np.array_equal(whole[:, 10:20], hashed_normal(7, rows[10:20], cols, 6, 3))
    assert abs(float(whole.mean())) < 0.02 and abs(float(whole.std()) - 1.0) < 0.02
    other = hashed_normal(8, rows, cols, 6, 3)
    assert abs(float(np.corrcoef(whole.ravel(), other.ravel())[0, 1])) < 0.02


@pytest.fixture(scope="module")
def noisy_blue_floor_capture(tmp_path_factory):
    """16 aligned frames of a fine texture with a smooth glare floor each (+0.01 to +0.03
    linear) and a moving highlight, blue's read noise 2.5x the others' (as JPEG's chroma
    leaves it), no sensor block (the noise is estimated); returns the capture and the floor
    truth: the diffuse plus the least floor any frame carries (what no envelope can take off)."""
    rng = np.random.default_rng(8)
    diffuse = textured_diffuse(rng, fine=True)
    ys, xs = np.mgrid[0:H, 0:W]
    frames, floors = [], []
    read = np.array([2.5, 1.0, 1.2]) * READ
    for k in range(16):
        floor = (0.01 + 0.02 * rng.random()) * (1 + 0.3 * np.cos(xs / 40.0 + k))
        floors.append(floor)
        lit = diffuse + floor[..., None].astype(np.float32) + blob(8 + 6 * k, 36, 6, 0.4)
        frames.append(record(lit, rng, read=read, shot=SHOT))
    root = tmp_path_factory.mktemp("bluefloor") / "capture"
    return write_capture(root, frames), diffuse + np.min(floors, axis=0)[..., None]


def channel_bias(image, truth_linear, mask):
    truth = np.rint(linear_to_srgb(truth_linear) * 255)
    err = (np.rint(np.clip(image, 0, 1) * 255) - truth)[mask]
    return float(np.mean(err**2)), err.mean(axis=0)


def test_lean_noise_stride_takes_the_noise_pick_off_the_lean(noisy_blue_floor_capture):
    """The split lean keeps its noise pick's mean: measured against the floor truth, 2.1-2.6
    levels low (MSE 6.9). Measured and taken off (lean_noise all, stride 4), it is 1.1-1.6 low
    (MSE 3.0: what is left is the lean itself, glare_multiplier 3); every pixel's own
    measurement (stride 1) gives the same within 0.15 level."""
    capture, floor_truth = noisy_blue_floor_capture
    inner = np.zeros((H, W), bool)
    inner[10:-10, 10:-10] = True
    kept, rec = run_stage(RobustMinCompositor, capture)
    taken, _ = run_stage(RobustMinCompositor, capture, lean_noise="all")
    dense, _ = run_stage(RobustMinCompositor, capture, lean_noise="all", lean_noise_stride=1)
    assert rec["noise_model"]["source"] == "data"
    mse_kept, bias_kept = channel_bias(kept["diffuse"].pixels, floor_truth, inner)
    mse_taken, bias_taken = channel_bias(taken["diffuse"].pixels, floor_truth, inner)
    _, bias_dense = channel_bias(dense["diffuse"].pixels, floor_truth, inner)
    assert mse_taken < 0.55 * mse_kept, (mse_taken, mse_kept)
    assert np.all(bias_taken - bias_kept > 0.8), (bias_taken, bias_kept)
    assert np.all(bias_taken < 0.0), bias_taken  # the lean still leans, without its noise
    assert np.abs(bias_dense - bias_taken).max() < 0.15, (bias_dense, bias_taken)


def test_lean_noise_stride_bands_give_the_same_result(noisy_blue_floor_capture, monkeypatch):
    """The lean's noise is measured on a grid fixed to the reference image and drawn from its
    position: bands of rows give the whole image's result."""
    from difftex.plugins.composite import bands

    capture, _ = noisy_blue_floor_capture
    # each sample counted as 1200 bytes: 16 MB make 16-row bands, 1024 MB one band (the
    # data noise estimate reads the same rows either way)
    monkeypatch.setattr(bands, "TEMPORARIES", 300)
    whole, rec1 = run_stage(
        RobustMinCompositor, capture, lean_noise="all", noise="data", memory_mb=1024.0
    )
    banded, rec2 = run_stage(
        RobustMinCompositor, capture, lean_noise="all", noise="data", memory_mb=16.0
    )
    assert rec1["bands"] == 1 and rec2["bands"] > 1
    assert np.abs(banded["diffuse"].pixels - whole["diffuse"].pixels).max() < 1e-5


def test_low_band_scale_finds_the_channel_whose_noise_is_correlated():
    """channel_low_band_scale on 12 frames of a fine texture with a smooth glare each: white
    noise in green and red, in blue the same sd drawn on a 2x2 grid (JPEG's chroma): a 2 px
    low band keeps about twice blue's share (measured 1.9x), the others read 1; with white
    noise everywhere every channel reads 1."""
    from difftex.plugins.composite.low_band_noise import channel_low_band_scale

    rng = np.random.default_rng(5)
    rows, width, n = 64, 240, 12
    texture = cv2.GaussianBlur(rng.random((rows, width, 3)).astype(np.float32), (0, 0), 0.7)
    xs = np.arange(width, dtype=np.float32)

    def frames(correlated_blue: bool) -> np.ndarray:
        out = []
        for k in range(n):
            glare = (0.01 + 0.02 * rng.random()) * (1 + 0.3 * np.cos(xs / 40.0 + k))
            noise = 0.01 * rng.standard_normal((rows, width, 3)).astype(np.float32)
            if correlated_blue:
                coarse = 0.01 * rng.standard_normal((rows // 2, width // 2)).astype(np.float32)
                noise[..., 0] = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)
            out.append(0.2 + 0.3 * texture + glare[None, :, None] + noise)
        return np.stack(out)

    valid = np.ones((n, rows, width), bool)
    blue = channel_low_band_scale(frames(True), valid)
    white = channel_low_band_scale(frames(False), valid)
    assert 1.6 < blue[0] < 2.3 and max(blue[1:]) < 1.1 and min(blue[1:]) == 1.0, blue
    assert max(white) < 1.1, white
