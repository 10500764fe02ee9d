"""agree.combine_agreeing: the mean of the samples that agree with the lowest within the noise.

Synthetic stacks of known mean. Levels are 8-bit sRGB levels converted to linear at mid grey
(encoded 0.5, linear 0.214): one level is ``LEVEL`` = 0.00363 linear (the sRGB decode's slope
there, 0.926, over 255).
"""

from __future__ import annotations

import numpy as np
import pytest

from difftex.plugins.composite.agree import (
    combine_agreeing,
    expected_min_offset,
    least_glare_frames,
    window_bias,
)
from difftex.plugins.composite.noise_model import FrameNoise, NoiseModel

LEVEL = 0.926 / 255.0
MU = 0.214


def constant_noise(n: int, sigma: float):
    """``variance_of`` with the same sd ``sigma`` (linear) for every frame and level."""

    def variance_of(mu):
        return np.broadcast_to(np.float32(sigma * sigma), (n,) + np.shape(mu))

    return variance_of


def stack(n, pixels, sigma, seed=0, mu=MU):
    """(n, 1, pixels, 3) honest samples of ``mu`` with sd ``sigma``."""
    rng = np.random.default_rng(seed)
    return (mu + sigma * rng.standard_normal((n, 1, pixels, 3))).astype(np.float32)


def ones(n, pixels):
    return np.ones((n, 1, pixels), bool), np.ones((n, 1, pixels), np.float32)


@pytest.mark.parametrize("n", [4, 8, 16, 30])
def test_honest_samples_unbiased_and_far_less_noisy_than_the_minimum(n):
    sigma = 2.0 * LEVEL
    x = stack(n, 20000, sigma, seed=n)
    valid, w = ones(n, 20000)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, sigma), k=2.0)
    err = (value[0] - MU) / LEVEL
    assert abs(err.mean()) < 0.15  # levels
    minimum = x[:, 0].min(axis=0)  # per channel, as compositor.min takes it
    min_err = (minimum - MU) / LEVEL
    # the minimum sits c_n sd low (its bias is what the window removes)
    assert min_err.mean() < -0.9 * expected_min_offset(n) * 2.0
    ratio = err.var() / min_err.var()
    # variance ratio to the minimum's: 0.58 (n 4), 0.38 (8), 0.24 (16), 0.16 (30)
    assert ratio < {4: 0.7, 8: 0.45, 16: 0.3, 30: 0.2}[n]
    # nearly all honest samples are combined (k 2: 95 %)
    assert support.mean() > 0.9 * n


def test_window_bias_table_is_what_the_correction_removes():
    # without the correction the honest-sample mean error is the table's, in luminance sd
    n, sigma = 4, 3.0 * LEVEL
    x = stack(n, 40000, sigma, seed=7)
    valid, w = ones(n, 40000)
    raw, _ = combine_agreeing(x, valid, w, constant_noise(n, sigma), correct=False)
    fixed, _ = combine_agreeing(x, valid, w, constant_noise(n, sigma))
    sig_l = sigma / np.sqrt(3.0)
    assert window_bias(4, 2.0, 3, True) < -0.05
    assert (raw[0].mean() - MU) / sig_l == pytest.approx(window_bias(4, 2.0, 3, True), abs=0.03)
    assert abs((fixed[0].mean() - MU) / LEVEL) < 0.05


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.7])
def test_glare_samples_rejected(fraction):
    n, pixels, sigma = 16, 20000, 1.5 * LEVEL
    rng = np.random.default_rng(3)
    x = stack(n, pixels, sigma, seed=4)
    glare = rng.random((n, 1, pixels)) < fraction
    glare[0] = False  # every pixel keeps an honest sample
    lift = rng.uniform(2.0, 50.0, (n, 1, pixels)).astype(np.float32) * sigma
    x = (x + (glare * lift)[..., None]).astype(np.float32)
    valid, w = ones(n, pixels)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, sigma))
    bias = (value[0] - MU).mean() / LEVEL
    assert abs(bias) < 0.5
    mean_all = (x[:, 0].mean(axis=0) - MU).mean() / LEVEL
    assert mean_all > 10  # the plain mean is far off: the glare is real
    honest = (~glare[:, 0]).sum(axis=0)
    # no sample lifted by more than 5 sd (8.7 luminance sd) is ever combined
    assert np.all(support[0] <= honest + (glare[:, 0] & (lift[:, 0] < 5 * sigma)).sum(axis=0))


def test_channels_come_from_the_same_frames():
    # one frame raised in red only. By 2 sd: its luminance (mean of the channels, sd
    # sigma / sqrt 3) is 1.15 sd up, inside the window, so every channel keeps it; by 6 sd:
    # 3.5 sd up, outside, so every channel drops it (a per-channel choice would mix frames)
    n, sigma = 8, 1.0 * LEVEL
    x = np.full((n, 1, 2, 3), MU, np.float32)
    x[3, 0, 0, 2] += 2.0 * sigma
    x[3, 0, 1, 2] += 6.0 * sigma
    valid, w = ones(n, 2)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, sigma), correct=False)
    assert support[0].tolist() == [n, n - 1]
    np.testing.assert_allclose(value[0, 0], [MU, MU, MU + 2.0 * sigma / n], rtol=1e-5)
    np.testing.assert_allclose(value[0, 1], [MU, MU, MU], rtol=1e-6)


def test_weights_respected():
    # two clusters that agree within the noise: the weighted mean follows the weights
    n, sigma = 4, 4.0 * LEVEL
    x = np.empty((n, 1, 1, 3), np.float32)
    x[:2] = MU
    x[2:] = MU + sigma  # within the window of either
    valid = np.ones((n, 1, 1), bool)
    w = np.array([1.0, 1.0, 3.0, 3.0], np.float32).reshape(n, 1, 1)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, sigma), correct=False)
    assert support[0, 0] == 4
    np.testing.assert_allclose(value[0, 0], MU + 0.75 * sigma, rtol=1e-5)
    # a zero weight has no say
    w0 = np.array([1.0, 1.0, 0.0, 0.0], np.float32).reshape(n, 1, 1)
    value0, _ = combine_agreeing(x, valid, w0, constant_noise(n, sigma), correct=False)
    np.testing.assert_allclose(value0[0, 0], MU, rtol=1e-5)


def test_inverse_variance_with_gains():
    # a frame recorded at gain 4 and divided back has 1/4 the read-noise sd: it weighs 16x
    n = 2
    model = NoiseModel(read_noise=4.0 * LEVEL, shot_noise=0.0, quant=0.0)
    noise = FrameNoise(model, np.array([[1.0] * 3, [4.0] * 3]))
    x = np.empty((n, 1, 1, 3), np.float32)
    x[0] = MU
    x[1] = MU + 2.0 * LEVEL  # within the first frame's window and the second's (1 level sd)
    valid, w = ones(n, 1)
    value, support = combine_agreeing(x, valid, w, noise, k=3.0, correct=False)
    assert support[0, 0] == 2
    np.testing.assert_allclose(value[0, 0], MU + 2.0 * LEVEL * 16 / 17, rtol=1e-5)


def test_support_counts_and_invalid_ignored():
    n, sigma = 6, 1.0 * LEVEL
    x = np.full((n, 1, 3, 3), MU, np.float32)
    x[:, 0, 0, :] += (np.arange(n) * 0.1 * sigma)[:, None]  # all agree: support 6
    x[4:, 0, 1, :] += 20 * sigma  # two glare samples: support 4
    x[0, 0, 2, :] = 0.0  # an invalid, very dark sample: ignored
    valid = np.ones((n, 1, 3), bool)
    valid[0, 0, 2] = False
    valid[1, 0, 1] = False  # and one invalid honest sample at pixel 1: support 3
    w = np.ones((n, 1, 3), np.float32)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, sigma), correct=False)
    assert support.dtype == np.int32 and value.dtype == np.float32
    assert support[0].tolist() == [6, 3, 5]
    np.testing.assert_allclose(value[0, 1], MU, rtol=1e-6)
    np.testing.assert_allclose(value[0, 2], MU, rtol=1e-6)


def test_no_valid_sample_gives_zero_and_one_sample_returns_it():
    n = 3
    x = stack(n, 4, LEVEL)
    valid = np.zeros((n, 1, 4), bool)
    valid[1, 0, 2] = True  # pixel 2 has a single sample
    w = np.ones((n, 1, 4), np.float32)
    value, support = combine_agreeing(x, valid, w, constant_noise(n, LEVEL))
    assert support[0].tolist() == [0, 0, 1, 0]
    np.testing.assert_array_equal(value[0, [0, 1, 3]], 0.0)
    np.testing.assert_array_equal(value[0, 2], x[1, 0, 2])
    # N = 1
    one, sup1 = combine_agreeing(x[:1], np.ones((1, 1, 4), bool), w[:1], constant_noise(1, LEVEL))
    np.testing.assert_array_equal(one, x[0])
    assert sup1.tolist() == [[1, 1, 1, 1]]


def test_dark_outlier_passed_over_with_min_support():
    # a dead-dark sample alone below the honest cluster: min_support 2 tries the next lowest
    n, sigma = 8, 1.0 * LEVEL
    x = stack(n, 1000, sigma, seed=11)
    x[0] = MU - 30 * sigma
    valid, w = ones(n, 1000)
    trusted, sup1 = combine_agreeing(x, valid, w, constant_noise(n, sigma))
    passed, sup2 = combine_agreeing(x, valid, w, constant_noise(n, sigma), min_support=2)
    assert np.all(sup1 == 1)
    np.testing.assert_allclose(trusted[0], x[0, 0], rtol=1e-6)  # as the minimum would
    assert abs((passed[0] - MU).mean() / LEVEL) < 0.15
    assert np.all(sup2 >= 2) and sup2.mean() > 6


def test_shape_error_names_the_arrays():
    with pytest.raises(ValueError, match="samples"):
        combine_agreeing(
            np.zeros((2, 1, 1, 3), np.float32),
            np.ones((2, 1, 2), bool),
            np.ones((2, 1, 1), np.float32),
            constant_noise(2, LEVEL),
        )


def test_least_glare_frames_keep_the_smooth_glare_out():
    # 12 frames, each with a smooth glare offset from 0 to 3 luminance sd (below the noise of
    # one sample, so the per-pixel window keeps most of them and averages their glare in: +1.7
    # levels); narrowed on the 8 px low band to the frames with about the least glare: +0.36
    n, h, w = 12, 48, 64
    sigma = 2.6 * LEVEL
    rng = np.random.default_rng(0)
    glare = np.linspace(0, 3, n)[:, None, None, None] * sigma / np.sqrt(3)
    x = (MU + glare + sigma * rng.standard_normal((n, h, w, 3))).astype(np.float32)
    valid = np.ones((n, h, w), bool)
    res = np.ones((n, h, w), np.float32)
    var = constant_noise(n, sigma)
    kept = least_glare_frames(x, valid, res, var, 8.0, 0.5)
    assert kept[:2].mean() > 0.9 and not kept[6:].any()
    every, _ = combine_agreeing(x, valid, res, var)
    least, support = combine_agreeing(x, kept, res, var)
    assert (every - MU).mean() / LEVEL > 1.2
    assert abs((least - MU).mean() / LEVEL) < 0.5
    assert np.all(support <= kept.sum(axis=0))


def test_median_seed_ignores_a_dark_minority():
    # 3 of 10 samples 20 sd dark (a misaligned edge): the lowest seed with min_support 2 takes
    # their cluster, the median seed the honest majority; both unbiased on honest samples
    n, sigma = 10, 1.0 * LEVEL
    x = stack(n, 5000, sigma, seed=5)
    valid, w = ones(n, 5000)
    var = constant_noise(n, sigma)
    for seed in ("lowest", "median"):
        value, _ = combine_agreeing(x, valid, w, var, seed=seed)
        assert abs((value[0] - MU).mean() / LEVEL) < 0.1
    x[:3] -= 20 * sigma
    low, _ = combine_agreeing(x, valid, w, var, min_support=2)
    med, support = combine_agreeing(x, valid, w, var, seed="median")
    assert (low[0] - MU).mean() / LEVEL < -15
    assert abs((med[0] - MU).mean() / LEVEL) < 0.15
    assert np.all(support <= 7)
    with pytest.raises(ValueError, match="seed"):
        combine_agreeing(x, valid, w, var, seed="middle")
