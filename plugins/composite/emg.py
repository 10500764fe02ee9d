"""``method: emg`` of ``compositor.robust_min``: the per-pixel maximum-likelihood diffuse value
under ``sample = diffuse + glare + noise`` with Gaussian noise and exponential glare >= 0.

Samples far above the estimate (highlights) pull on it weakly, samples below strongly, so where
glare is small against the noise the estimate is the mean (no noise bias) and where it is large
it approaches the lowest samples (:func:`emg_envelope`). The glare scale per pixel comes from
the frames' low bands, where noise is small (:func:`glare_scale_map`, :func:`band_glare`);
:func:`split_lean` keeps only the smooth part of a leaning envelope's offset.
:func:`emg_composite` is the whole method on one band of rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from difftex.imaging import in_every_channel
from difftex.parallel import fill_rows, map_in_order

from .envelope import Combined, lowest_sample, lowpass_noise_factor, masked_lowpass
from .lean_noise import lean_noise_bias
from .noise_model import FrameNoise

#: emg: glare scales below noise / this are treated as this (Gaussian limit, finite numbers)
MAX_NOISE_TO_GLARE = 20.0
#: lean_noise_stride without a fine glare band: the low bands the lean's noise is measured on
LEAN_NOISE_LOW_SIGMA = 2.0


def noise_excess_factor(n: int, draws: int = 4000) -> float:
    """E[median(z_(2..n)) - z_(1)] for n standard normal samples: how far, in noise sd, the
    median of the other samples lies above the lowest when there is no glare at all (seeded
    Monte Carlo, cached)."""
    if n < 2:
        return 0.0
    cached = _EXCESS_CACHE.get(n)
    if cached is None:
        z = np.sort(np.random.default_rng(n).standard_normal((draws, n)), axis=1)
        cached = float(np.mean(np.median(z[:, 1:], axis=1) - z[:, 0]))
        _EXCESS_CACHE[n] = cached
    return cached


_EXCESS_CACHE: dict[int, float] = {}


def glare_scale_map(
    lows: np.ndarray,
    low_valid: np.ndarray,
    low_sigma: np.ndarray | None = None,
    noise_weight: float = 1.0,
) -> np.ndarray:
    """Per pixel and channel, the typical glare a frame adds above the least-glare frame.

    The median excess of the frames' low bands over the lowest one (the lowest itself left
    out); the part of it that noise alone would give (``low_sigma`` x
    :func:`noise_excess_factor` of the number of frames there) is taken off, and the rest
    divided by ln 2 (the mean of an exponential distribution with that median). The low band
    has little noise, so this measures glare; the median ignores the few frames with a strong
    highlight there. (h, w, 3) float32; 0 where fewer than two frames have a low band.
    """
    if lows.shape[0] < 2:
        return np.zeros(lows.shape[1:], np.float32)
    ordered = np.sort(np.where(low_valid[..., None], lows, np.float32(np.inf)), axis=0)
    count = low_valid.sum(axis=0)  # (h, w); the lowest is ordered[0]
    median = sorted_median_excess(ordered, count)
    if low_sigma is not None:
        factors = np.array(
            [noise_excess_factor(int(c)) for c in range(ordered.shape[0] + 1)], np.float32
        )
        median = np.maximum(median - noise_weight * factors[count][..., None] * low_sigma, 0.0)
    return (median / math.log(2.0)).astype(np.float32)


def sorted_median_excess(ordered: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Median of ``ordered[1:count] - ordered[0]`` per pixel and channel (the excess of the other
    samples over the lowest), 0 where ``count < 2``. ``ordered`` (N, h, w, C) sorted along axis
    0 with each pixel's ``count`` valid samples first: the median is read off the sorted array
    (the middle one, or the mean of the middle two), as ``np.nanmedian`` would give it without
    sorting again."""
    others = np.maximum(count - 1, 1)[None, ..., None]  # samples besides the lowest
    lo = 1 + (others - 1) // 2
    hi = 1 + others // 2
    middle = np.take_along_axis(
        ordered, np.broadcast_to(lo, (1,) + ordered.shape[1:]), 0
    ) + np.take_along_axis(ordered, np.broadcast_to(hi, (1,) + ordered.shape[1:]), 0)
    with np.errstate(invalid="ignore"):  # inf - inf where nothing is valid
        median = middle[0] * np.float32(0.5) - ordered[0]
    return np.where((count >= 2)[..., None], median, 0.0).astype(np.float32)


def emg_envelope(
    stack: np.ndarray,
    valid: np.ndarray,
    sigma: np.ndarray,
    glare: np.ndarray,
    start: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    outlier_sigma: float = 4.0,
    iterations: int = 12,
) -> np.ndarray:
    """Reference function: the maximum-likelihood diffuse value under additive glare.

    Model: a sample is ``x_k = D + S_k + n_k`` with noise ``n_k ~ N(0, sigma_k^2)`` and glare
    ``S_k >= 0`` exponential with mean ``glare`` (per pixel): each sample's density is an
    exponentially modified Gaussian. Samples far above D (glare, highlights) then pull on D only
    weakly (the exponential tail), samples below it strongly (the Gaussian tail): where glare is
    small against the noise the estimate is close to the mean (no noise bias), where it is
    large it approaches the lowest samples (the minimum's behaviour), continuously. A sample
    more than ``outlier_sigma`` sigma *below* the estimate (a misaligned edge, a dead pixel)
    is mixed with a flat outlier density, so a lone dark sample cannot drag the value down.

    ``stack`` (N, h, w, C) linear, ``valid`` (N, h, w), ``sigma`` (N, h, w, C),
    ``glare`` (h, w, C), ``start`` (h, w, C) the first guess, ``weights`` (N, h, w) per-sample
    log-likelihood weights (resolution). Damped Newton steps on the weighted log-likelihood
    (at most 2 sigma each). Returns (h, w, C) float32.
    """
    from scipy.special import log_ndtr

    sig = np.maximum(np.asarray(sigma, np.float64), 1e-7)
    # glare below 1/20 of the noise is no glare (the density is then Gaussian); the bound
    # keeps sigma / glare, and the cancellation in the gradient, finite
    mu = np.maximum(np.asarray(glare, np.float64)[None], sig / MAX_NOISE_TO_GLARE)
    lam = 1.0 / mu
    a = sig * lam  # sigma / glare
    w = valid.astype(np.float64) if weights is None else (valid * weights).astype(np.float64)
    w = w[..., None]
    x = np.where(valid[..., None], stack, 0.0).astype(np.float64)
    D = np.asarray(start, np.float64).copy()

    def log_emg(r):
        z = r / sig - a
        return np.log(lam) + 0.5 * a * a - lam * r + log_ndtr(z), z

    # density level of a sample outlier_sigma below the estimate: the outlier floor
    floor, _ = log_emg(np.float32(-outlier_sigma) * sig)
    max_step = 2.0 * sig.max(axis=0)
    for _ in range(iterations):
        r = x - D[None]
        logf, z = log_emg(r)
        h = np.exp(-0.5 * z * z - 0.9189385 - log_ndtr(z))  # phi / Phi
        rho = 1.0 / (1.0 + np.exp(np.clip(floor - logf, -50, 50)))  # not an outlier
        grad = (w * rho * (lam - h / sig)).sum(axis=0)
        curv = (w * rho * (-h * (z + h)) / (sig * sig)).sum(axis=0)
        step = -grad / np.minimum(curv, -1e-30)
        D = D + np.clip(step, -max_step, max_step)
    return D.astype(np.float32)


def shared_by_frames(per_frame: np.ndarray) -> bool:
    """Whether ``per_frame`` (N, ...) is one array broadcast over its frames (stride 0), as
    :class:`~.noise_model.FrameNoise` gives every frame's variance when all gains are 1."""
    return per_frame.ndim > 0 and per_frame.shape[0] > 1 and per_frame.strides[0] == 0


def noise_sd(variance: np.ndarray) -> np.ndarray:
    """``sqrt(variance)``, kept a broadcast view when every frame shares one variance (the
    square root of one frame's, not of N copies)."""
    if shared_by_frames(variance):
        return np.broadcast_to(np.sqrt(variance[0]), variance.shape)
    return np.sqrt(variance)


def band_glare(
    stack,
    valid,
    sigma,
    res,
    band_sigma,
    noise_excess_weight,
    rows=None,
    keep_lows=False,
    low_band_scale=None,
):
    """:func:`glare_scale_map` of the frames' Gaussian ``band_sigma`` low bands, and where it
    is defined (at least two frames have a low band there), on the band's ``rows`` (a slice;
    None: all of them). ``sigma`` (N, h, w, 3): each sample's noise sd; ``res`` (N, h, w):
    resolution (an enlarged frame's noise is correlated over several reference pixels, so its
    low band keeps more of it), both of those rows only. The low bands are taken over the
    whole band (their Gaussian reaches across its rows), the map, per pixel, only where it is
    wanted: the band's halo is read for the low bands, not combined. ``keep_lows``: also
    return the low bands and their validity on those rows. ``low_band_scale`` (C,): the
    noise each channel's low band keeps relative to the white-noise share (None: 1)."""
    lows, low_valid = frame_lows(stack, valid, band_sigma, slice(None) if rows is None else rows)
    factor = np.minimum(1.0, lowpass_noise_factor(band_sigma) / np.sqrt(res))
    if shared_by_frames(sigma):  # the median of s x f_k is s x the median of f_k (s >= 0)
        low_sigma_map = sigma[0] * np.median(factor, axis=0)[..., None]
    else:
        low_sigma_map = np.median(sigma * factor[..., None], axis=0)
    if low_band_scale is not None:
        low_sigma_map = low_sigma_map * np.asarray(low_band_scale, np.float32)
    glare = np.empty(lows.shape[1:], np.float32)

    def rows(part: slice) -> None:  # per pixel: the rows in threads give the same map
        glare[part] = glare_scale_map(
            lows[:, part], low_valid[:, part], low_sigma_map[part], noise_excess_weight
        )

    fill_rows(rows, lows.shape[1])
    if keep_lows:
        return glare, low_valid.sum(axis=0) >= 2, lows, low_valid
    return glare, low_valid.sum(axis=0) >= 2


def emg_composite(
    stack,
    valid,
    resolution,
    noise: FrameNoise,
    *,
    k=3.0,
    min_support=2,
    glare_sigma=8.0,
    glare_fine_sigma=2.0,
    resolution_power=2.0,
    glare_multiplier=1.0,
    outlier_sigma=4.0,
    noise_excess_weight=1.0,
    detail_glare_multiplier=None,
    lean_sigma=0.0,
    envelope: Callable = emg_envelope,
    keep: tuple[int, int] | None = None,
    lean_noise: str = "keep",
    lean_noise_stride: int = 4,
    origin: tuple[int, int] = (0, 0),
    noise_seed: int = 0,
) -> Combined:
    """Reference function of ``method: emg``: :func:`emg_envelope` per pixel, the glare scale
    from the frames' low bands (Gaussian ``glare_sigma``; :func:`glare_scale_map` x
    ``glare_multiplier``), each sample
    weighted by ``min(resolution, 1) ** resolution_power`` (an enlarged, blurred frame has
    less say on fine texture), started from the lowest supported cluster
    (:func:`robust_envelope`, which also gives the value where no frame has a low band).

    **Split lean** (``lean_sigma > 0``): a glare scale inflated by ``glare_multiplier`` makes
    the estimate lean towards the lowest samples, which takes off part of the glare that
    every frame carries, but also picks each pixel's luckiest noise draw. The first is smooth
    (the glare floor is), the second is fine-grained. So the envelope is solved twice: with
    ``detail_glare_multiplier`` (the glare as measured: close to the mean of the clean
    samples, little noise) and with ``glare_multiplier``; the result is the first plus the
    Gaussian (``lean_sigma``) low band of their difference: the lean's offset without its
    noise (:func:`split_lean`). ``lean_sigma = 0``: the ``glare_multiplier`` envelope alone.
    ``lean_noise = "all"``: the mean shift the noise alone gives the leaning envelope is
    measured on every ``lean_noise_stride``-th pixel (:func:`~.lean_noise.lean_noise_bias`;
    ``origin`` = the band's (row, column) in the reference, ``noise_seed`` its noise draws)
    and taken off the lean before its low band.
    ``envelope``: the function that solves it, :func:`emg_envelope` or one with its signature
    and results (a device kernel).

    **Glare bands** (``glare_sigma``, ``glare_fine_sigma``): the glare scale is the frames'
    spread above the lowest one that noise does not explain, and each band over-states it for
    its own reason. On a fine texture a narrow band spreads without any glare: an oblique
    frame's blur and a residual misalignment of 0.1 px both move a 2 px band of stone or print
    by more than its noise, and that, read as glare, makes the envelope lean on a coat with none
    (docs/best.md). A wide band spreads a compact highlight over its
    neighbours. So the scale is measured on both and the smaller taken per pixel (the wide
    band alone where the fine one is 0 = off; the fine one where the wide band has fewer than
    two frames, near data edges).
    """
    height = stack.shape[1]
    # the envelope is per pixel: solved only on the rows kept and the split lean's reach
    # around them; the glare bands read the whole band for their low bands
    debias = lean_sigma > 0 and lean_noise == "all"
    e0, e1 = envelope_rows(height, keep, lean_sigma, lean_noise_stride if debias else 0)
    part = slice(e0, e1)
    seed = lowest_sample(stack[:, part], valid[:, part])
    sigma = noise_sd(noise(seed))
    res = np.clip(resolution[:, part], 1e-3, 1.0).astype(np.float32)
    scale = noise.model.low_band_scale
    glare, defined = band_glare(
        stack, valid, sigma, res, glare_sigma, noise_excess_weight, part, low_band_scale=scale
    )
    lows = None
    if glare_fine_sigma > 0:
        fine, _, *lows = band_glare(
            stack, valid, sigma, res, glare_fine_sigma, noise_excess_weight, part, debias, scale
        )
        glare = np.where(defined[..., None], np.minimum(glare, fine), fine)
    if debias and not lows:
        lows = frame_lows(stack, valid, LEAN_NOISE_LOW_SIGMA, part)
    stack, valid = stack[:, part], valid[:, part]
    covered = valid.any(axis=0)
    weights = res ** np.float32(resolution_power)
    value = envelope(
        stack,
        valid,
        sigma,
        glare * np.float32(glare_multiplier),
        seed,
        weights,
        outlier_sigma=outlier_sigma,
    )
    if lean_sigma > 0:
        detail_multiplier = 1.0 if detail_glare_multiplier is None else detail_glare_multiplier
        detail = envelope(
            stack,
            valid,
            sigma,
            glare * np.float32(detail_multiplier),
            seed,
            weights,
            outlier_sigma=outlier_sigma,
        )
        if debias:
            value = value - lean_noise_bias(
                lows[0],
                lows[1],
                sigma,
                glare * np.float32(glare_multiplier),
                weights,
                envelope,
                origin=(origin[0] + e0, origin[1]),
                stride=lean_noise_stride,
                seed=noise_seed,
                outlier_sigma=outlier_sigma,
            )
        value = split_lean(detail, value, covered, lean_sigma)
    value = np.where(covered[..., None], np.maximum(value, 0.0), 0.0).astype(np.float32)
    within = np.abs(stack - value[None]) <= k * noise_sd(noise(value))
    agree = in_every_channel(within, valid).sum(axis=0)
    del within
    if (e0, e1) == (0, height):
        return Combined(value, agree, covered)
    # back to the band's rows; rows outside [e0, e1) are not kept by the caller
    whole = Combined(
        np.zeros((height,) + value.shape[1:], np.float32),
        np.zeros((height,) + agree.shape[1:], agree.dtype),
        np.zeros((height,) + covered.shape[1:], bool),
    )
    whole.value[part], whole.agree[part], whole.covered[part] = value, agree, covered
    return whole


def envelope_rows(
    height: int, keep: tuple[int, int] | None, lean_sigma: float, cell: int = 0
) -> tuple[int, int]:
    """The rows of a band the envelope is solved on: ``keep`` (None: all) and, with a split
    lean, its Gaussian's reach around them (OpenCV's kernel radius for that sd is at most
    ``ceil(4 sd)``; one row more), so the rows kept are exactly those of the whole band;
    ``cell`` rows more where the lean's noise is measured on a grid of that step (the rows of
    a band before its first grid row take the next one, not the one above as in the whole
    image)."""
    if keep is None:
        return 0, height
    margin = int(math.ceil(4 * lean_sigma)) + 1 + cell if lean_sigma > 0 else 0
    return max(0, keep[0] - margin), min(height, keep[1] + margin)


def frame_lows(stack, valid, band_sigma, rows):
    """Every frame's Gaussian ``band_sigma`` low band (over the whole band) and where it is
    valid, on ``rows`` (a slice)."""
    lows = np.empty_like(stack)
    low_valid = np.empty_like(valid)

    def low_band(i: int) -> None:
        lows[i], low_valid[i] = masked_lowpass(stack[i], valid[i], band_sigma)

    for _ in map_in_order(low_band, range(stack.shape[0])):  # frames in threads
        pass
    low_valid &= valid
    return [lows[:, rows], low_valid[:, rows]]


def split_lean(
    detail: np.ndarray, leaning: np.ndarray, covered: np.ndarray, sigma: float
) -> np.ndarray:
    """Reference function: ``detail`` plus the low band (Gaussian ``sigma``, normalised over
    ``covered``) of ``leaning - detail``.

    ``leaning`` is an estimate pulled towards the lowest samples (less of the glare floor, more
    noise and a noise bias), ``detail`` one close to the mean of the clean samples: the low
    band of the difference is the smooth offset of leaning (the part of the floor it removes,
    and the average of its noise bias), its high band the extra noise, which is left out.
    """
    diff = np.where(covered[..., None], leaning - detail, 0.0).astype(np.float32)
    offset, _ = masked_lowpass(diff, covered, sigma)
    return (detail + offset).astype(np.float32)


__all__ = [
    "emg_envelope",
    "emg_composite",
    "glare_scale_map",
    "sorted_median_excess",
    "noise_excess_factor",
    "band_glare",
    "split_lean",
    "envelope_rows",
    "noise_sd",
    "shared_by_frames",
    "MAX_NOISE_TO_GLARE",
]
