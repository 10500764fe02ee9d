"""``method: agree`` of ``compositor.robust_min``: per pixel, the resolution-weighted mean of the
samples that agree with the lowest within the noise (:func:`combine_agreeing`).

Why not the minimum: the lowest of n honest samples lies about ``c_n`` sd below their mean
(1.0 sd for n = 4, 1.8 for 16, 2.0 for 30) and keeps one sample's noise. Glare only ever adds
light, so the samples that agree with the lowest within the noise are the glare-free ones, and
their mean has neither fault. A one-sided rule ("within k sd above the minimum") is still biased
low: it is anchored on the minimum's own noise draw and cuts the upper tail of the honest
samples. Here the window is *symmetric* about the current estimate (a truncated Gaussian
centred on its mean has that mean), seeded by the lowest sample raised by the expected offset of
a minimum, and re-centred a few times; samples above the window are glare and never come back.
Glare that lifts a sample by less than about k sd cannot be told from noise at one pixel and is
averaged in; :func:`least_glare_frames` narrows the frames on a low band first, where it shows
(docs/best.md, "Combining the agreeing samples").

The set is chosen on luminance (the mean of the channels: channel-order agnostic, and for equal
channel noise the least noisy combination), so a pixel's three channels come from the same
frames: a per-channel choice would mix frames and shift the colour of the noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache

import numpy as np

#: the variance of a sample's luminance (mean of 3 channels) is the sum of theirs / 9
_LUMA_VAR = np.float32(1.0 / 9.0)


@cache
def expected_min_offset(n: int) -> float:
    """-E[min of n standard normal samples] (0 for n <= 1): how far, in sd, the lowest of n
    honest samples lies below their mean on average (Blom's approximation, within 0.01 sd
    for n <= 1000)."""
    if n <= 1:
        return 0.0
    from statistics import NormalDist

    return -NormalDist().inv_cdf((1.0 - 0.375) / (n + 0.25))


@cache
def window_bias(
    n: int, k: float, iterations: int, monotone: bool, seed: str = "lowest", draws: int = 8000
) -> float:
    """Mean error of :func:`combine_agreeing` on ``n`` honest samples (no glare), in one
    sample's luminance sd: what selection bias the symmetric window leaves (the seed's noise
    shifts where the window settles; a low start cuts the top of the honest spread). Seeded
    Monte Carlo, cached; at k = 2 about -0.11 luminance sd for n = 4 and -0.04 for n = 30
    (-0.06 and -0.025 of one channel's sd)."""
    if n <= 1:
        return 0.0
    rng = np.random.default_rng(1000 + n)
    x = rng.standard_normal((n, draws, 3)).astype(np.float32)
    ok = np.ones((n, draws), bool)
    lum = x.mean(axis=2)
    start = np.argmin(lum, axis=0) if seed == "lowest" else np.argsort(lum, axis=0)[(n - 1) // 2]

    def unit(mu):
        return np.broadcast_to(np.float32(1.0), (n,) + mu.shape)

    est, _, _ = _agree_flat(
        x, lum, ok, ok.astype(np.float32), unit, start, k, iterations, monotone, seed == "lowest"
    )
    return float(est.mean() * math.sqrt(3.0))


def _min_offsets(count: np.ndarray) -> np.ndarray:
    """:func:`expected_min_offset` of each pixel's valid-sample count (float32)."""
    top = int(count.max()) if count.size else 0
    table = np.array([expected_min_offset(i) for i in range(top + 1)], np.float32)
    return table[count]


def _variances(variance_of: Callable, mu: np.ndarray, n: int) -> tuple[np.ndarray, bool]:
    """``variance_of`` on a flat (P, 3) estimate: ``(variances, shared)``. The callable takes an
    image (h, w, 3), so the pixels are passed as one row. Where it returns one variance
    broadcast to every frame (:class:`~.noise_model.FrameNoise` with unit gains: a stride of 0
    along the frames) the variances are (P, 3) and ``shared`` is True (N times less work; the
    inverse-variance weights then cancel in the mean); otherwise (N, P, 3)."""
    var = np.asarray(variance_of(mu[None]), np.float32)
    if var.ndim == 4 and var.strides[0] == 0:
        return var[0].reshape(mu.shape[0], 3), True
    return var.reshape(n, mu.shape[0], 3), False


def _agree_flat(
    x: np.ndarray,
    lum: np.ndarray,
    ok: np.ndarray,
    w: np.ndarray,
    variance_of: Callable,
    seed: np.ndarray,
    k: float,
    iterations: int,
    monotone: bool = True,
    min_offset: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric-window iteration on flat pixels: ``x`` (N, P, 3), ``lum`` (N, P), ``ok``
    (N, P), ``w`` (N, P) > 0 where ok, ``seed`` (P,) index of the sample to start from.
    Returns ``(value (P, 3), in_window (N, P), variance (P, 3))``: the last window's
    variances, averaged over the frames."""
    n, p = lum.shape
    cols = np.arange(p)
    count = ok.sum(axis=0)
    start = x[seed, cols]  # (P, 3)
    all_var, shared = _variances(variance_of, start, n)
    var = all_var if shared else all_var[seed, cols]  # (P, 3) of the seed's frame
    sig_l = np.sqrt(var.sum(axis=1) * _LUMA_VAR)
    # raise the seed by the expected offset of the minimum of `count` honest samples; each
    # channel by its share of the luminance's offset (its regression on the luminance)
    offset = (_min_offsets(count) if min_offset else np.zeros(p, np.float32)) / np.maximum(
        sig_l, np.float32(1e-20)
    )
    est = start + offset[:, None] * var * np.float32(1.0 / 3.0)
    upper = np.full((1, p) if shared else (n, p), np.inf, np.float32)
    in_window = ok.copy()
    k = np.float32(k)
    tiny = np.float32(1e-20)
    for it in range(max(1, iterations)):
        # the first window uses the variances at the seed (a few sd away: the same sd to a
        # few percent), one evaluation of the noise model fewer
        var, shared = (all_var, shared) if it == 0 else _variances(variance_of, est, n)
        # one sample's luminance sd: (1, P) when every frame shares it, else (N, P)
        sig = np.sqrt(var.sum(axis=-1) * _LUMA_VAR)
        if shared:
            sig = sig[None]
        reach = k * sig
        centre = est.mean(axis=1)[None]  # (1, P)
        window = ok & (lum >= centre - reach)
        # what once sat above the window is glare: the window's top only ever comes down
        upper = np.minimum(upper, centre + reach) if monotone else centre + reach
        window &= lum <= upper
        weight = w * window  # (N, P)
        if shared:
            total = weight.sum(axis=0)
            mean = np.einsum("np,npc->pc", weight, x) / np.maximum(total, tiny)[:, None]
        else:
            weight3 = weight[..., None] / np.maximum(var, tiny)
            total = weight3.sum(axis=0)[:, 0]
            mean = np.einsum("npc,npc->pc", weight3, x) / np.maximum(
                weight3.sum(axis=0), np.float32(1e-30)
            )
        has = total > 0
        est = np.where(has[:, None], mean, est).astype(np.float32)
        in_window = np.where(has[None], window, in_window)
    return est, in_window, var if shared else var.mean(axis=0)


def combine_agreeing(
    samples: np.ndarray,
    valid: np.ndarray,
    weights: np.ndarray,
    variance_of: Callable[[np.ndarray], np.ndarray],
    k: float = 2.0,
    *,
    iterations: int = 3,
    min_support: int = 1,
    candidates: int = 3,
    monotone: bool = True,
    correct: bool = True,
    seed: str = "lowest",
) -> tuple[np.ndarray, np.ndarray]:
    """Reference function: per pixel, the weighted mean of the samples that agree with the
    lowest within ``k`` noise sd.

    Parameters
    ----------
    samples
        (N, h, w, 3) float32 linear radiance, gain-compensated.
    valid
        (N, h, w) bool: where each sample exists.
    weights
        (N, h, w) float32 >= 0: each sample's weight (its view's resolution at the pixel); the
        mean weights a sample by ``weight / variance``.
    variance_of
        ``mu (h, w, 3) -> (N, h, w, 3)``: each sample's variance at the value ``mu``
        (:class:`~.noise_model.FrameNoise` has this signature).
    k
        half-width of the agreement window, in one sample's luminance sd at the estimate.
    iterations
        re-centring passes of the window (it settles in 2-4).
    min_support
        a seed whose window ends with fewer samples than this (where that many are valid) is
        taken for an outlier below the data (a seam, a dead pixel) and the next lowest sample
        is tried, up to ``candidates`` of them; the lowest seed's result is kept if none does.
        1 (default) trusts a lone lowest sample as the minimum does: with few frames and much
        glare the only glare-free sample is often alone, and passing it over takes a glare one.

    monotone
        a sample once above the window stays out (the window's top only comes down).
    seed
        ``lowest`` (raised by the minimum's expected offset) or ``median``: the sample of median
        luminance, for samples already narrowed to about the least glare
        (:func:`least_glare_frames`), where a minority of dark outliers must not hold the seed;
        ``min_support`` applies to the lowest seed only.
    correct
        subtract the selection bias the window leaves on honest samples
        (:func:`window_bias` of the support), mapped to each channel by its regression on the
        luminance; without it the mean error is up to -0.06 sd (n = 4, k = 2).

    Returns
    -------
    value, support
        (h, w, 3) float32 linear and (h, w) int32, the number of samples combined; 0 and 0
        where no sample is valid.

    Per pixel: the set is chosen on luminance so the three channels come from the same frames;
    the start is the lowest sample raised by the expected offset of a minimum
    (:func:`expected_min_offset`); each pass keeps the samples within ``k`` sd of the estimate
    on either side, never one above the previous passes' windows, and takes their mean.
    """
    samples = np.asarray(samples, np.float32)
    n, h, wd, c = samples.shape
    if c != 3 or valid.shape != (n, h, wd) or weights.shape != (n, h, wd):
        raise ValueError(
            f"combine_agreeing: samples (N, h, w, 3), valid and weights (N, h, w); got "
            f"{samples.shape}, {valid.shape}, {weights.shape}"
        )
    p = h * wd
    x = samples.reshape(n, p, 3)
    ok = np.asarray(valid, bool).reshape(n, p)
    # a zero weight still lets a lone sample give its pixel a value, with no say elsewhere
    w = np.maximum(np.asarray(weights, np.float32).reshape(n, p), np.float32(1e-12))
    lum = x.mean(axis=2)
    count = ok.sum(axis=0)
    covered = count > 0
    masked = np.where(ok, lum, np.inf)
    if seed == "median":
        # the sample of median luminance: no order-statistics offset, and a minority of dark
        # outliers (a misaligned edge) cannot hold it; for frames already narrowed to those of
        # about the least glare (least_glare_frames)
        ordered = np.argsort(masked, axis=0, kind="stable")
        middle = np.maximum(count - 1, 0) // 2
        first = np.take_along_axis(ordered, middle[None], axis=0)[0]
        del ordered
    elif seed == "lowest":
        first = np.argmin(masked, axis=0)
    else:
        raise ValueError(f"combine_agreeing: seed must be lowest or median, not {seed!r}")
    # the first seed over every pixel at once (no copy of the stack)
    value, window, var = _agree_flat(
        x, lum, ok, w, variance_of, first, k, iterations, monotone, seed == "lowest"
    )
    support = window.sum(axis=0).astype(np.int32)
    need = np.minimum(count, max(1, int(min_support)))
    todo = np.flatnonzero(covered & (support < need))
    if todo.size and candidates > 1 and seed == "lowest":
        var = np.array(var, np.float32)  # may be a read-only broadcast of one frame's
        order = np.argsort(masked[:, todo], axis=0, kind="stable")
        for j in range(1, min(int(candidates), n)):
            live = count[todo] > j
            todo, order = todo[live], order[:, live]
            if todo.size == 0:
                break
            est, win, var_j = _agree_flat(
                x[:, todo],
                lum[:, todo],
                ok[:, todo],
                w[:, todo],
                variance_of,
                order[j],
                k,
                iterations,
                monotone,
            )
            got = win.sum(axis=0).astype(np.int32)
            done = got >= need[todo]
            value[todo[done]] = est[done]
            var[todo[done]] = var_j[done]
            support[todo[done]] = got[done]
            todo, order = todo[~done], order[:, ~done]
    value[~covered] = 0.0
    support[~covered] = 0
    if correct:
        value = _debias(value, support, var, k, iterations, monotone, seed)
    return value.reshape(h, wd, 3), support.reshape(h, wd)


def _debias(value, support, var, k, iterations, monotone, seed) -> np.ndarray:
    """``value`` (P, 3) less the honest-sample selection bias of its support (luminance sd,
    :func:`window_bias`), each channel by its share ``var_j / (3 sigma_L)``; ``var`` (P, 3):
    the last window's variances averaged over the frames (the bias is a property of the set,
    not of one frame)."""
    top = int(support.max()) if support.size else 0
    table = np.array(
        [window_bias(s, float(k), int(iterations), bool(monotone), seed) for s in range(top + 1)],
        np.float32,
    )
    bias = table[support]
    if not np.any(bias):
        return value
    sig_l = np.sqrt(var.sum(axis=1) * _LUMA_VAR)
    shift = (bias / np.maximum(sig_l, np.float32(1e-20)))[:, None] * var * np.float32(1 / 3)
    return (value - shift).astype(np.float32)


def least_glare_frames(
    samples: np.ndarray,
    valid: np.ndarray,
    resolution: np.ndarray,
    variance_of: Callable[[np.ndarray], np.ndarray],
    sigma_px: float,
    tolerance: float,
    k: float = 2.0,
    shift_px: float = 0.0,
) -> np.ndarray:
    """Reference function: per pixel, the frames whose smooth glare is within ``tolerance``
    noise sd of the least: ``valid`` narrowed, (N, h, w) bool, for :func:`combine_agreeing`.

    Glare a coat reflects varies smoothly over the sample, and a sample's noise does not: on a
    Gaussian low band (``sigma_px``, normalised over each frame's valid pixels) of each frame's
    luminance the noise is ``lowpass_noise_factor / sqrt(resolution)`` of a sample's (0.035 at
    8 px), so glare far below the per-pixel noise shows. Per pixel, a frame is kept when its
    low band lies at most ``tolerance`` x one sample's luminance sd (at the lowest low band)
    plus ``k`` of its own low-band sd above the lowest low band: the per-pixel window then
    averages only frames that carry about the least glare, not every frame within the noise of
    it (those average their glare in: +1.8 levels on the studio scene at k 2).

    ``shift_px``: residual misalignment tolerated. A frame a fraction of a pixel off moves its
    low band by that times the low band's gradient, which on a grout line is more than the
    glare tolerance; without it the frames kept at an edge are those shifted onto the dark side.
    The reach grows by ``shift_px`` times the gradient of the frames' mean low band.
    """
    import cv2

    from .envelope import lowpass_noise_factor

    n = samples.shape[0]
    lum = samples.mean(axis=3)
    lows = np.empty(lum.shape, np.float32)
    for i in range(n):
        m = valid[i].astype(np.float32)
        num = cv2.GaussianBlur(lum[i] * m, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
        den = cv2.GaussianBlur(m, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
        lows[i] = num / np.maximum(den, np.float32(1e-6))
    masked = np.where(valid, lows, np.inf)
    lowest = np.argmin(masked, axis=0)
    floor = np.take_along_axis(masked, lowest[None], axis=0)[0]
    floor_rgb = np.take_along_axis(samples, lowest[None, ..., None], axis=0)[0]
    level = np.where(np.isfinite(floor), 1.0, 0.0)[..., None] * np.maximum(floor_rgb, 0.0)
    var = np.asarray(variance_of(level.astype(np.float32)), np.float32)  # (N, h, w, 3)
    sig_l = np.sqrt(var.sum(axis=3) * _LUMA_VAR)  # (N, h, w)
    res = np.clip(resolution, 1e-3, 1.0)
    sig_low = sig_l * np.float32(lowpass_noise_factor(sigma_px)) / np.sqrt(res)
    reach = np.float32(tolerance) * sig_l.min(axis=0)[None] + np.float32(k) * sig_low
    if shift_px > 0:
        counts = valid.sum(axis=0)
        mean_low = np.where(valid, lows, 0.0).sum(axis=0) / np.maximum(counts, 1)
        gx = cv2.Sobel(mean_low.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(mean_low.astype(np.float32), cv2.CV_32F, 0, 1, ksize=3) / 8.0
        reach = reach + np.float32(shift_px) * np.sqrt(gx * gx + gy * gy)[None]
    return valid & (lows - floor[None] <= reach)


__all__ = ["combine_agreeing", "expected_min_offset", "least_glare_frames", "window_bias"]
