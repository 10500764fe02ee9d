"""Lower envelopes by windows of noise sd: ``method: window`` and ``method: two_band`` of
``compositor.robust_min``, and the pieces the EMG envelope shares with them.

``window`` (:func:`single_band_composite`) is the inverse-variance mean of the samples within
``k`` sigma of the lowest supported cluster (:func:`robust_envelope`). ``two_band``
(:func:`two_band_composite`) takes the low band from the least-glare frames and the high band
from the best-resolved clean frames: glare on a coat is mostly smooth and a frame's noise
mostly lives in fine detail. Every function takes and returns linear radiance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from .noise_model import FrameNoise


def robust_envelope(
    stack: np.ndarray,
    valid: np.ndarray,
    variance: Callable[[np.ndarray], np.ndarray],
    *,
    k: float = 3.0,
    iterations: int = 2,
    min_support: int = 2,
    candidates: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Reference function: the noise-aware lower envelope of a stack of linear samples.

    ``stack`` (N, h, w, C), ``valid`` (N, h, w), ``variance(mu)`` -> (N, h, w, C) each
    sample's variance at value ``mu``. Per pixel and channel:

    1. seed: the lowest of the ``candidates`` smallest samples that at least ``min_support``
       samples (itself included) lie within ``k`` sigma of; a lone dark sample (a misaligned
       edge, a dead pixel) is passed over. Where none is supported, the minimum.
    2. ``iterations`` times: the inverse-variance mean of the samples within ``k`` sigma of the
       current value. Those above are highlights; those far below are outliers.

    Returns ``(value (h, w, C), in_window (N, h, w, C))``: the samples the value was averaged
    from. Pixels no frame covers are 0 with no sample in the window.
    """
    n_frames = stack.shape[0]
    inf = np.float32(np.inf)
    data = np.where(valid[..., None], stack, inf)
    covered = valid.any(axis=0)
    ordered = np.sort(data, axis=0)
    value = ordered[0].copy()
    if min_support > 1 and n_frames > 1:
        chosen = np.zeros(value.shape, bool)
        for j in range(min(candidates, n_frames)):
            cand = ordered[j]
            finite = np.isfinite(cand)
            safe = np.where(finite, cand, 0.0).astype(np.float32)
            tol = k * np.sqrt(variance(safe))
            support = (np.abs(data - safe[None]) <= tol).sum(axis=0)
            ok = finite & (support >= min_support) & ~chosen
            value[ok] = cand[ok]
            chosen |= ok
        del chosen
    del ordered
    value = np.where(np.isfinite(value), value, 0.0).astype(np.float32)
    in_window = np.zeros(stack.shape, bool)
    for _ in range(max(1, iterations)):
        var = variance(value)
        in_window = valid[..., None] & (np.abs(stack - value[None]) <= k * np.sqrt(var))
        weight = in_window / np.maximum(var, np.float32(1e-20))
        total = weight.sum(axis=0)
        mean = (weight * stack).sum(axis=0) / np.maximum(total, np.float32(1e-30))
        value = np.where(total > 0, mean, value).astype(np.float32)
    value[~covered] = 0.0
    return value, in_window


def lowest_sample(stack: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per pixel and channel the lowest valid sample of ``stack`` (N, h, w, C) under ``valid``
    (N, h, w), 0 where none is valid (float32): the envelopes' first guess."""
    low = np.where(valid[..., None], stack, np.float32(np.inf)).min(axis=0)
    return np.where(np.isfinite(low), low, 0.0).astype(np.float32)


def masked_lowpass(
    image: np.ndarray, valid: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian low band of ``image`` over its ``valid`` pixels (normalised convolution), and
    ``valid`` eroded by ``2 sigma`` (image and band edges are not eroded: only data borders)."""
    blurred = cv2.GaussianBlur(
        np.where(valid[..., None], image, 0).astype(np.float32),
        (0, 0),
        sigma,
        borderType=cv2.BORDER_REFLECT,
    )
    weight = cv2.GaussianBlur(
        valid.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT
    )
    low = blurred / np.maximum(weight, np.float32(1e-6))[..., None]
    radius = max(1, int(math.ceil(2 * sigma)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    inner = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE)
    return low.astype(np.float32), inner.astype(bool)


def lowpass_noise_factor(sigma: float) -> float:
    """sd of white noise after a Gaussian of ``sigma`` px, per unit sd: 1 / (2 sqrt(pi) sigma)."""
    return min(1.0, 1.0 / (2.0 * math.sqrt(math.pi) * sigma))


@dataclass
class Combined:
    """One band's result: linear value, frames agreeing per pixel, unconfirmed pixels."""

    value: np.ndarray  # (h, w, 3) linear
    agree: np.ndarray  # (h, w) int: frames agreeing on the value in every channel
    covered: np.ndarray  # (h, w) bool
    high_band_frames: np.ndarray | None = None  # (h, w) effective number of high-band frames


def single_band_composite(
    stack, valid, noise: FrameNoise, *, k=3.0, iterations=2, min_support=2
) -> Combined:
    """:func:`robust_envelope` at full resolution (``two_band: false``)."""
    value, in_window = robust_envelope(
        stack, valid, noise, k=k, iterations=iterations, min_support=min_support
    )
    agree = in_window.all(axis=3).sum(axis=0)
    return Combined(value, agree, valid.any(axis=0))


def two_band_composite(
    stack,
    valid,
    resolution,
    noise: FrameNoise,
    *,
    k=3.0,
    iterations=2,
    min_support=2,
    low_sigma=2.0,
    resolution_power=2.0,
    k_low=1.0,
    glare_tolerance=0.1,
    glare_extrapolation=0.0,
) -> Combined:
    """Reference function of the resolution-aware composite (see the module docstring).

    ``stack`` (N, h, w, 3) linear, ``valid`` (N, h, w), ``resolution`` (N, h, w): each frame's
    resolution at each reference pixel (:func:`warp_resolution`, 1 = as sharp as the reference).

    Glare on a coat is mostly smooth and always adds, and a frame's noise mostly lives in fine
    detail; so the two bands are taken from different frames:

    - **low band**: the lowest cluster of the frames' Gaussian low bands
      (:func:`robust_envelope` with ``k_low``, single samples trusted: a lone low value here
      is the frame with the least glare, not a seam), whose noise is the frame noise times the
      blur's reduction (``lowpass_noise_factor / sqrt(resolution)``: an enlarged frame's noise
      is correlated over several reference pixels);
    - **high band**: the frame minus its low band, averaged over every frame whose low band is
      within ``max(k sigma, glare_tolerance x value)`` of the low band chosen (smooth glare
      leaves the high band alone, a highlight does not), weighted by
      ``min(resolution, 1) ** resolution_power / variance``; then, once, frames whose
      full-resolution sample exceeds the result by more than that tolerance (a sharp highlight
      the low band smoothed away) are left out and the mean is taken again.

    A frame *agrees* at a pixel when its full-resolution sample is within ``k`` sigma of the
    result in every channel (the confidence). Pixels where no frame has a low band (within
    ``2 low_sigma`` of every frame's edge) take the full-resolution envelope.
    """
    n = stack.shape[0]
    lows = np.empty_like(stack)
    low_valid = np.empty_like(valid)
    for i in range(n):
        lows[i], low_valid[i] = masked_lowpass(stack[i], valid[i], low_sigma)
    low_valid &= valid
    res = np.clip(resolution, 1e-3, 1.0).astype(np.float32)
    factor = np.minimum(1.0, lowpass_noise_factor(low_sigma) / np.sqrt(res))
    factor2 = (factor * factor)[..., None]

    def low_variance(mu):
        return noise(mu) * factor2

    low, _ = robust_envelope(
        lows, low_valid, low_variance, k=k_low, iterations=iterations, min_support=1
    )
    if glare_extrapolation > 0 and n > 1:
        ordered = np.sort(np.where(low_valid[..., None], lows, np.float32(np.inf)), axis=0)
        gap = ordered[1] - ordered[0]
        gap = np.where(np.isfinite(gap), gap, 0.0).astype(np.float32)
        low = np.maximum(low - np.float32(glare_extrapolation) * gap, 0.0).astype(np.float32)
        del ordered

    def tolerance(mu):
        return np.maximum(k * np.sqrt(noise(mu)), np.float32(glare_tolerance) * mu[None])

    clean_low = low_valid & ((lows - low[None]) <= tolerance(low)).all(axis=3)
    highs = stack - lows
    del lows
    base_weight = (res ** np.float32(resolution_power))[..., None] / np.maximum(
        noise(low), np.float32(1e-20)
    )
    full, full_window = robust_envelope(
        stack, valid, noise, k=k, iterations=iterations, min_support=min_support
    )
    has_low = low_valid.any(axis=0)

    def combine(use):
        w = base_weight * use[..., None]
        total = w.sum(axis=0)
        high = (w * highs).sum(axis=0) / np.maximum(total, np.float32(1e-30))
        ok = total > 0
        return np.where(ok, low + high, full).astype(np.float32), w

    first, _ = combine(clean_low)
    bright = ((stack - first[None]) > tolerance(first)).any(axis=3)
    use = clean_low & valid & ~bright
    value, w = combine(use)
    nothing_left = ~use.any(axis=0) & clean_low.any(axis=0)
    value[nothing_left] = first[nothing_left]
    value[~has_low] = full[~has_low]
    agree_full = valid & (np.abs(stack - value[None]) <= k * np.sqrt(noise(value))).all(axis=3)
    agree = agree_full.sum(axis=0)
    w1 = w[..., 0]
    effective = (w1.sum(axis=0) ** 2) / np.maximum((w1 * w1).sum(axis=0), np.float32(1e-30))
    return Combined(value, agree, valid.any(axis=0), effective)


__all__ = [
    "robust_envelope",
    "masked_lowpass",
    "lowest_sample",
    "lowpass_noise_factor",
    "Combined",
    "single_band_composite",
    "two_band_composite",
]
