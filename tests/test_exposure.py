"""Exposure compensation: per-frame per-channel gains relative to the reference.

The jittered capture is the small studio scene rendered with the simulator's per-frame exposure
jitter (``camera.exposure_jitter``, ``camera.white_balance_jitter``); its truth records every
frame's true gains (``exposure_gain_rgb``) and its diffuse truth is the un-jittered one.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.plugins.composite.exposure import (
    ToneCurve,
    estimate_contrast_gain,
    estimate_gain,
    linear_to_srgb,
    srgb_slope,
    srgb_to_linear,
    tone_curve_for,
    vignette_at,
)
from difftex.plugins.composite.robust import RobustMinCompositor
from difftex.stage import StageContext

#: the jittered studio capture: 8 % exposure drift (all channels) plus 2 % white balance drift
pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
JITTER = {"camera__exposure_jitter": 0.08, "camera__white_balance_jitter": 0.02}


def test_srgb_round_trip_and_slope():
    e = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.abs(linear_to_srgb(srgb_to_linear(e)) - e).max() < 2e-6
    x = np.array([0.001, 0.02, 0.2, 0.7], np.float32)
    h = 1e-4
    numeric = h / (linear_to_srgb(x + h / 2) - linear_to_srgb(x - h / 2))
    assert np.allclose(srgb_slope(x), numeric, rtol=2e-2)
    assert tone_curve_for({"sensor": {"tone_curve": "linear"}}, 8).name == "linear"
    assert tone_curve_for({}, 32).name == "linear"
    assert tone_curve_for(None, 8) == ToneCurve("srgb")


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("name", ["srgb", "linear"])
def test_decode_of_stored_frames_is_to_linear_of_to_float(dtype, name):
    """The table lookup the band loader decodes frames with gives exactly the values of
    to_linear(to_float(frame)), for every stored value and on an image."""
    from difftex.imageio import to_float

    tone = ToneCurve(name)
    every = np.arange(np.iinfo(dtype).max + 1, dtype=dtype)
    assert np.array_equal(tone.decode(every), tone.to_linear(to_float(every)))
    image = np.random.default_rng(1).integers(0, np.iinfo(dtype).max + 1, (7, 9, 3)).astype(dtype)
    decoded = tone.decode(image)
    assert decoded.dtype == np.float32 and decoded.shape == image.shape
    assert np.array_equal(decoded, tone.to_linear(to_float(image)))
    floats = to_float(image)
    assert np.array_equal(tone.decode(floats), tone.to_linear(floats))


def test_vignette_model():
    v = vignette_at(np.array([0.0, 49.5, 99.0]), np.array([0.0, 39.5, 79.0]), 100, 80, 0.3)
    assert np.allclose(v, [0.7, 1.0, 0.7], atol=1e-6)


def test_contrast_gain_ignores_additive_glare():
    """Texture x gain + a smooth additive glare: the plain ratio reads the glare as exposure,
    the band-pass contrast ratio does not."""
    rng = np.random.default_rng(0)
    h, w = 160, 200
    texture = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 2.0)
    texture = 0.1 + 0.3 * (texture - texture.min()) / np.ptp(texture)
    ys, xs = np.mgrid[0:h, 0:w]
    glare = (0.04 + 0.03 * np.sin(xs / 60.0))[..., None].astype(np.float32)
    gain = np.array([0.85, 0.9, 1.1])
    frame = texture * gain.astype(np.float32)
    reference = texture + glare
    contrast = estimate_contrast_gain(frame, reference)
    ratio = estimate_gain(frame, reference)
    assert np.allclose(contrast.gain, gain, rtol=0.015)
    assert np.abs(ratio.gain - gain).max() > 0.08


@pytest.fixture(scope="module")
def jittered(sim_capture_factory, sim_capture):
    """The studio capture with per-frame exposure jitter, and the same capture without."""
    return open_capture(sim_capture_factory("studio", **JITTER)), open_capture(sim_capture)


def true_gains_bgr(capture) -> list[np.ndarray]:
    return [np.array(f["exposure_gain_rgb"], np.float64)[::-1] for f in capture.truth.raw["frames"]]


def composite(capture, **params):
    homographies = {i: np.asarray(H, np.float64) for i, H in enumerate(capture.truth.homographies)}
    n = len(capture.frames)
    scores = Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n)))
    ctx = StageContext("composite", RobustMinCompositor.defaults() | params, seed=0)
    out = RobustMinCompositor().run(
        ctx, capture=capture, alignment=Alignment(homographies=homographies), scores=scores
    )
    return out["diffuse"].pixels, ctx.record


def material_mse(capture, image):
    truth = capture.truth.load("diffuse_reference")
    mask = cv2.imread(str(capture.truth.root / "material_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    mask = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    err = np.rint(np.clip(image, 0, 1) * 255) - np.rint(truth * 255)
    return float(np.mean(err[mask] ** 2))


@pytest.fixture(scope="module")
def compensated(jittered):
    """The jittered capture composited with exposure compensation: (image, record)."""
    return composite(jittered[0], exposure=True)


def test_gains_recovered(jittered, compensated):
    """Every gain the stage applies is within 4.5 % of the simulator's true gain; every frame
    more than 10 % off gets its gain applied; frames it leaves alone are within 6 % of 1 or
    flagged unreliable."""
    capture, _ = jittered
    truth = true_gains_bgr(capture)
    assert np.all(truth[0] == 1.0)
    assert max(np.abs(g - 1).max() for g in truth) > 0.15  # the jitter is real
    _, record = compensated
    applied = 0
    for key, entry in record["gains"].items():
        true = truth[int(key)]
        if entry["applied"] == "yes":
            applied += 1
            assert np.allclose(entry["gain_bgr"], true, rtol=0.045), (key, true, entry)
        elif "unreliable" not in entry["applied"]:
            assert np.abs(true - 1).max() < 0.10, (key, true, entry)
    assert applied >= 6


def test_exposure_jitter_compensated(jittered, compensated):
    """Without compensation the under-exposed frames win the lower envelope (MSE ~80); with it
    the result is as good as the un-jittered capture's."""
    capture, original = jittered
    assert (
        capture.truth.load("diffuse_reference").tobytes()
        == original.truth.load("diffuse_reference").tobytes()
    )
    off, _ = composite(capture, exposure=False)
    on, _ = compensated
    clean, _ = composite(original, exposure=False)
    mse_off, mse_on, mse_clean = (material_mse(capture, im) for im in (off, on, clean))
    assert mse_off > 40
    assert mse_on < 0.1 * mse_off
    assert mse_on < 1.25 * mse_clean + 0.5
