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

The set is chosen on luminance (the mean of the channels: channel-order agnostic, and for equal
channel noise the least noisy combination), so a pixel's three channels come from the same
frames: a per-channel choice would mix frames and shift the colour of the noise.
"""

from __future__ import annotations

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


def _min_offsets(count: np.ndarray) -> np.ndarray:
    """:func:`expected_min_offset` of each pixel's valid-sample count (float32)."""
    top = int(count.max()) if count.size else 0
    table = np.array([expected_min_offset(i) for i in range(top + 1)], np.float32)
    return table[count]


def _variances(variance_of: Callable, mu: np.ndarray, n: int) -> np.ndarray:
    """``variance_of`` on a flat (P, 3) estimate, as (N, P, 3): the callable takes an image
    (h, w, 3), so the pixels are passed as one row."""
    return np.asarray(variance_of(mu[None]), np.float32).reshape(n, mu.shape[0], 3)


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
) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric-window iteration on flat pixels: ``x`` (N, P, 3), ``lum`` (N, P), ``ok``
    (N, P), ``w`` (N, P) > 0 where ok, ``seed`` (P,) index of the sample to start from.
    Returns ``(value (P, 3), in_window (N, P))``."""
    n, p = lum.shape
    cols = np.arange(p)
    count = ok.sum(axis=0)
    start = x[seed, cols]  # (P, 3)
    var = _variances(variance_of, start, n)[seed, cols]  # (P, 3) of the seed's frame
    sig_l = np.sqrt(var.sum(axis=1) * _LUMA_VAR)
    # raise the seed by the expected offset of the minimum of `count` honest samples; each
    # channel by its share of the luminance's offset (its regression on the luminance)
    offset = _min_offsets(count) / np.maximum(sig_l, np.float32(1e-20))
    est = start + offset[:, None] * var * np.float32(1.0 / 3.0)
    upper = np.full((n, p), np.inf, np.float32)
    in_window = ok.copy()
    k = np.float32(k)
    for _ in range(max(1, iterations)):
        var = _variances(variance_of, est, n)  # (N, P, 3)
        sig = np.sqrt(var.sum(axis=2) * _LUMA_VAR)  # (N, P) one sample's luminance sd
        centre = est.mean(axis=1)  # (P,)
        dist = lum - centre[None]
        window = ok & (np.abs(dist) <= k * sig)
        # what once sat above the window is glare: the window's top only ever comes down
        if monotone:
            upper = np.minimum(upper, centre[None] + k * sig)
            window &= lum <= upper
        weight = (w * window)[..., None] / np.maximum(var, np.float32(1e-20))
        total = weight.sum(axis=0)
        mean = (weight * x).sum(axis=0) / np.maximum(total, np.float32(1e-30))
        has = total[:, 0] > 0
        est = np.where(has[:, None], mean, est).astype(np.float32)
        in_window = np.where(has[None], window, in_window)
    return est, in_window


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
        is tried, up to ``candidates`` of them; the first seed's result is kept if none does.
        1 (default) trusts a lone lowest sample as the minimum does: with few frames and much
        glare the only glare-free sample is often alone, and passing it over takes a glare one.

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
    order = np.argsort(np.where(ok, lum, np.inf), axis=0, kind="stable")
    value = np.zeros((p, 3), np.float32)
    support = np.zeros(p, np.int32)
    todo = np.flatnonzero(covered)
    first_value = first_support = None
    need = np.minimum(count, max(1, int(min_support)))
    for j in range(max(1, min(int(candidates), n))):
        if todo.size == 0:
            break
        seed = order[j, todo]
        est, window = _agree_flat(
            x[:, todo],
            lum[:, todo],
            ok[:, todo],
            w[:, todo],
            variance_of,
            seed,
            k,
            iterations,
            monotone,
        )
        got = window.sum(axis=0).astype(np.int32)
        if j == 0:
            first_value, first_support = est, got
            first_index = todo
        done = got >= need[todo]
        value[todo[done]] = est[done]
        support[todo[done]] = got[done]
        todo = todo[~done & (count[todo] > j + 1)]
    if first_value is not None:
        # pixels no candidate resolved keep the lowest sample's result
        left = covered & (support == 0)
        pos = np.searchsorted(first_index, np.flatnonzero(left))
        value[left] = first_value[pos]
        support[left] = first_support[pos]
    return value.reshape(h, wd, 3), support.reshape(h, wd)


__all__ = ["combine_agreeing", "expected_min_offset"]
