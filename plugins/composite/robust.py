"""``compositor.robust_min``: a noise-, glare- and resolution-aware lower envelope of the aligned
frames, with a confidence map (docs/best.md).

The paper's per-pixel minimum has faults that this stage removes:

- **Noise bias.** The minimum of k noisy samples lies about 1.3 sigma (k = 6) to 1.7 sigma
  (k = 13) below their mean, and keeps a single sample's noise. The default ``method: emg``
  is the per-pixel maximum-likelihood value under ``sample = diffuse + glare + noise`` with
  Gaussian noise (the capture's noise model) and exponential glare >= 0
  (:func:`emg_envelope`): samples far above the estimate (highlights) pull on it weakly,
  samples below strongly, so where glare is small against the noise the estimate is the mean
  (no noise bias) and where it is large it approaches the lowest samples. The glare scale per
  pixel comes from the frames' low bands, where noise is small (:func:`glare_scale_map`).
  ``method: window`` is the simpler inverse-variance mean of the samples within ``k`` sigma of
  the lowest supported cluster (:func:`robust_envelope`).
- **The lean's noise.** The default glare prior (``glare_multiplier`` 3) leans towards the
  lowest samples: it takes off part of the smooth glare floor every frame carries, and picks
  each pixel's luckiest noise draw. With ``lean_sigma_px`` > 0 the envelope is also solved
  with the glare as measured (``detail_glare_multiplier``) and only the low band of the
  lean's offset is kept (:func:`split_lean`): the floor correction without its noise.
- **Blur from oblique frames.** A frame seen at a grazing angle, warped onto the reference, is
  an enlargement of fewer pixels; a minimum keeps its darker, blurred value on fine texture.
  Each sample is weighted by how well its frame resolves that pixel (:func:`warp_resolution`:
  the smallest singular value of the Jacobian of the warp, frame pixels per reference pixel,
  capped at 1) to the power ``resolution_power``. ``method: two_band`` goes further: low band
  from the least-glare frames, high band from the best-resolved clean frames
  (:func:`two_band_composite`).
- **Exposure and vignetting.** With ``exposure: true`` each frame's per-channel gain relative
  to the reference is estimated from texture contrast
  (:func:`difftex.plugins.exposure.estimate_contrast_gain`) and divided out; a vignetting
  strength in the capture's sensor block is undone per frame.

All of it happens in linear radiance: frames are decoded with the tone curve (sRGB unless the
sensor block or a float format says linear), combined, and encoded back.

Noise model (:class:`NoiseModel`): variance ``shot * x + read^2 + quant * slope(x)^2`` for the
linear signal x (1 = clipping), where ``slope`` maps an encoded step to linear and ``quant``
is the encoded quantisation (step^2 / 12) plus, for JPEG, compression error. With ``noise:
auto`` it comes from the capture's ``metadata.sensor`` (``read_noise``, ``shot_noise``,
``bit_depth``) when present; it is estimated from the data (:func:`estimate_noise`: per-pixel
MAD across the frames, binned by level, fitted by non-negative least squares) when it is not,
and for JPEG frames the larger of the two is used at each level.

Outputs: ``diffuse`` (encoded like the frames), ``diffuse_flat`` and ``confidence``. With a
vignetting strength in the sensor block, ``diffuse`` carries the reference frame's vignetting
(``vignetting_output: reference``: what the reference camera records, as the truth's
``diffuse_reference``) and ``diffuse_flat`` does not (the flat texture, as ``diffuse_texture``):
wire the reprojector to ``diffuse_flat`` so the texture is flat (best.yaml does); without
vignetting both are the same image. ``confidence``: per pixel the fraction of the
used frames that agree on the diffuse value (``agreeing / frames used``, grey, [0, 1]). A pixel
where fewer than ``min_support`` frames agree is *unconfirmed*: no two frames saw it with the
same (lowest) value, so it may never have been seen without a highlight; the record gives their
fraction (``unconfirmed_fraction``) and the mean confidence.

Memory: the frames are warped onto the reference in bands of rows and stacked as float32;
each band holds about ``12 x frames x width x 3 x 4`` bytes per row, and the band height is
chosen so that this stays under ``memory_mb`` (a halo of rows around each band keeps the low
band exact). With one band every frame is decoded once; with more, once per band.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from difftex.artifacts import Alignment, Image, Scores
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param
from difftex.stage import Stage, StageContext

from .minimum import composite_record, frames_to_use
from .exposure import ToneCurve, frame_gain, tone_curve_for, vignette_at
from ..geometry import warp_to_reference

MAD_TO_SIGMA = 1.4826
#: a gain estimate whose per-channel ratio spread (robust sd) exceeds this is not trusted
MAX_GAIN_SPREAD = 0.1
#: emg: glare scales below noise / this are treated as this (Gaussian limit, finite numbers)
MAX_NOISE_TO_GLARE = 20.0
#: bytes of temporaries per stacked float32 sample during combination (sort, masks, weights)
TEMPORARIES = 12


# --------------------------------------------------------------------------- noise

@dataclass(frozen=True)
class NoiseModel:
    """Variance of one linear sample: ``shot * x + read^2 + quant * slope(x)^2``."""

    read_noise: float
    shot_noise: float
    quant: float                     # encoded-domain variance (quantisation, compression)
    tone: ToneCurve = ToneCurve("srgb")
    source: str = "sensor"
    floor: "NoiseModel | None" = None  # take the larger variance of self and floor

    def variance(self, linear: np.ndarray) -> np.ndarray:
        x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
        slope = self.tone.slope(x)
        var = (np.float32(self.shot_noise) * x + np.float32(self.read_noise ** 2)
               + np.float32(self.quant) * slope * slope)
        if self.floor is not None:
            var = np.maximum(var, self.floor.variance(x))
        return var.astype(np.float32)

    def sigma_levels(self, linear: float = 0.18) -> float:
        """The noise at ``linear`` in 8-bit levels of the encoded value (for the record)."""
        x = np.float32(linear)
        return float(np.sqrt(self.variance(np.array([x]))[0]) / self.tone.slope(np.array([x]))[0]
                     * 255.0)

    def info(self) -> dict:
        out = {"source": self.source, "read_noise": float(self.read_noise),
               "shot_noise": float(self.shot_noise), "quant": float(self.quant),
               "tone_curve": self.tone.name,
               "sigma_levels_at_0.18": round(self.sigma_levels(0.18), 4),
               "sigma_levels_at_0.03": round(self.sigma_levels(0.03), 4)}
        if self.floor is not None:
            out["floor"] = self.floor.info()
        return out


def quantisation_variance(bit_depth: int) -> float:
    """Encoded-domain variance of rounding to ``bit_depth`` bits (0 for float frames)."""
    if bit_depth >= 32:
        return 0.0
    step = 1.0 / (2 ** bit_depth - 1)
    return step * step / 12.0


def sensor_noise(metadata: dict | None, bit_depth: int, tone: ToneCurve) -> NoiseModel | None:
    """The noise model of the capture's ``metadata.sensor`` block, or None if it has none.

    Keys read: ``read_noise`` (sd, linear units, 1 = clipping), ``shot_noise`` (variance per
    unit signal; ``gain`` is accepted as its alias), ``white_level`` (values are rescaled so it
    is 1), ``bit_depth``.
    """
    sensor = (metadata or {}).get("sensor")
    if not isinstance(sensor, dict):
        return None
    read = sensor.get("read_noise")
    shot = sensor.get("shot_noise", sensor.get("gain"))
    if not isinstance(read, (int, float)) or not isinstance(shot, (int, float)):
        return None
    white = float(sensor.get("white_level") or 1.0)
    bits = int(sensor.get("bit_depth") or bit_depth)
    return NoiseModel(float(read) / white, float(shot) / white, quantisation_variance(bits),
                      tone, "sensor")


def estimate_noise(stack: np.ndarray, valid: np.ndarray, tone: ToneCurve, bit_depth: int,
                   bins: int = 16, min_frames: int = 4) -> NoiseModel | None:
    """Reference function: a noise model fitted to the spread of aligned linear samples.

    ``stack`` (N, H, W, 3) linear, ``valid`` (N, H, W). For every pixel-channel seen by at least
    ``min_frames`` frames, the MAD about the median (x 1.4826) is a highlight-robust estimate of
    one sample's sd (a highlight raises a minority of samples). Pixels are binned by their median
    level (quantiles); each bin's median sd squared is one point of ``variance(x)``, and
    ``a x + b + c slope(x)^2`` is fitted by non-negative least squares. Texture that small
    misalignments or blur disturb raises the spread; that is the spread the consistency test
    must tolerate, so it is kept. Returns None with too few samples.
    """
    from scipy.optimize import nnls

    n = valid.sum(axis=0)
    use = n >= min_frames
    if use.sum() < bins * 20:
        return None
    data = np.where(valid[..., None], stack, np.nan)[:, use]       # (N, P, 3)
    med = np.nanmedian(data, axis=0)
    mad = np.nanmedian(np.abs(data - med[None]), axis=0) * MAD_TO_SIGMA
    med, mad = med.ravel(), mad.ravel()
    # MAD of n samples under-estimates sd slightly for small n; finite-sample factor
    finite = np.isfinite(med) & np.isfinite(mad) & (med < 0.95)
    med, mad = med[finite], mad[finite]
    if med.size < bins * 20:
        return None
    edges = np.quantile(med, np.linspace(0, 1, bins + 1))
    xs, vs = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (med >= lo) & (med <= hi)
        if sel.sum() < 20:
            continue
        xs.append(float(np.median(med[sel])))
        vs.append(float(np.median(mad[sel])) ** 2)
    if len(xs) < 3:
        return None
    x = np.array(xs)
    slope = tone.slope(x.astype(np.float32)).astype(np.float64)
    design = np.column_stack([x, np.ones_like(x), slope ** 2])
    weights = 1.0 / np.maximum(np.array(vs), 1e-12)       # relative error per bin
    coef, _ = nnls(design * weights[:, None] ** 0.5, np.array(vs) * weights ** 0.5)
    shot, read2, quant = (float(c) for c in coef)
    return NoiseModel(math.sqrt(read2), shot, max(quant, quantisation_variance(bit_depth)), tone,
                      "data")


class FrameNoise:
    """Per-frame variance of gain-compensated samples: a frame recorded ``g`` times the
    reference's signal, divided by ``g``, has variance ``variance(g x) / g^2``."""

    def __init__(self, model: NoiseModel, gains: np.ndarray):
        self.model = model
        self.gains = np.asarray(gains, np.float32).reshape(-1, 1, 1, 3)

    def __call__(self, mu: np.ndarray) -> np.ndarray:
        """(N, h, w, 3) variances of each frame's sample at the value ``mu`` (h, w, 3)."""
        return self.model.variance(self.gains * mu[None]) / (self.gains * self.gains)


# --------------------------------------------------------------------------- combination

def robust_envelope(stack: np.ndarray, valid: np.ndarray,
                    variance: Callable[[np.ndarray], np.ndarray], *, k: float = 3.0,
                    iterations: int = 2, min_support: int = 2,
                    candidates: int = 3) -> tuple[np.ndarray, np.ndarray]:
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


def masked_lowpass(image: np.ndarray, valid: np.ndarray, sigma: float) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Gaussian low band of ``image`` over its ``valid`` pixels (normalised convolution), and
    ``valid`` eroded by ``2 sigma`` (image and band edges are not eroded: only data borders)."""
    blurred = cv2.GaussianBlur(np.where(valid[..., None], image, 0).astype(np.float32), (0, 0),
                               sigma, borderType=cv2.BORDER_REFLECT)
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma,
                              borderType=cv2.BORDER_REFLECT)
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

    value: np.ndarray          # (h, w, 3) linear
    agree: np.ndarray          # (h, w) int: frames agreeing on the value in every channel
    covered: np.ndarray        # (h, w) bool
    high_band_frames: np.ndarray | None = None   # (h, w) effective number of high-band frames


def single_band_composite(stack, valid, noise: FrameNoise, *, k=3.0, iterations=2,
                          min_support=2) -> Combined:
    """:func:`robust_envelope` at full resolution (``two_band: false``)."""
    value, in_window = robust_envelope(stack, valid, noise, k=k, iterations=iterations,
                                       min_support=min_support)
    agree = in_window.all(axis=3).sum(axis=0)
    return Combined(value, agree, valid.any(axis=0))


def two_band_composite(stack, valid, resolution, noise: FrameNoise, *, k=3.0, iterations=2,
                       min_support=2, low_sigma=2.0, resolution_power=2.0, k_low=1.0,
                       glare_tolerance=0.1, glare_extrapolation=0.0) -> Combined:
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

    low, _ = robust_envelope(lows, low_valid, low_variance, k=k_low, iterations=iterations,
                             min_support=1)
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
        noise(low), np.float32(1e-20))
    full, full_window = robust_envelope(stack, valid, noise, k=k, iterations=iterations,
                                        min_support=min_support)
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


def glare_scale_map(lows: np.ndarray, low_valid: np.ndarray,
                    low_sigma: np.ndarray | None = None, noise_weight: float = 1.0) -> np.ndarray:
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
    count = low_valid.sum(axis=0)                         # (h, w); the lowest is ordered[0]
    median = sorted_median_excess(ordered, count)
    if low_sigma is not None:
        factors = np.array([noise_excess_factor(int(c)) for c in range(ordered.shape[0] + 1)],
                           np.float32)
        median = np.maximum(median - noise_weight * factors[count][..., None] * low_sigma, 0.0)
    return (median / math.log(2.0)).astype(np.float32)


def sorted_median_excess(ordered: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Median of ``ordered[1:count] - ordered[0]`` per pixel and channel (the excess of the other
    samples over the lowest), 0 where ``count < 2``. ``ordered`` (N, h, w, C) sorted along axis
    0 with each pixel's ``count`` valid samples first: the median is read off the sorted array
    (the middle one, or the mean of the middle two), as ``np.nanmedian`` would give it without
    sorting again."""
    others = np.maximum(count - 1, 1)[None, ..., None]    # samples besides the lowest
    lo = 1 + (others - 1) // 2
    hi = 1 + others // 2
    middle = (np.take_along_axis(ordered, np.broadcast_to(lo, (1,) + ordered.shape[1:]), 0)
              + np.take_along_axis(ordered, np.broadcast_to(hi, (1,) + ordered.shape[1:]), 0))
    with np.errstate(invalid="ignore"):                 # inf - inf where nothing is valid
        median = middle[0] * np.float32(0.5) - ordered[0]
    return np.where((count >= 2)[..., None], median, 0.0).astype(np.float32)


def emg_envelope(stack: np.ndarray, valid: np.ndarray, sigma: np.ndarray, glare: np.ndarray,
                 start: np.ndarray, weights: np.ndarray | None = None, *,
                 outlier_sigma: float = 4.0, iterations: int = 12) -> np.ndarray:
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
    a = sig * lam                                       # sigma / glare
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
        h = np.exp(-0.5 * z * z - 0.9189385 - log_ndtr(z))     # phi / Phi
        rho = 1.0 / (1.0 + np.exp(np.clip(floor - logf, -50, 50)))  # not an outlier
        grad = (w * rho * (lam - h / sig)).sum(axis=0)
        curv = (w * rho * (-h * (z + h)) / (sig * sig)).sum(axis=0)
        step = -grad / np.minimum(curv, -1e-30)
        D = D + np.clip(step, -max_step, max_step)
    return D.astype(np.float32)


def band_glare(stack, valid, sigma, res, band_sigma, noise_excess_weight):
    """:func:`glare_scale_map` of the frames' Gaussian ``band_sigma`` low bands, and where it
    is defined (at least two frames have a low band there). ``sigma`` (N, h, w, 3): each
    sample's noise sd; ``res`` (N, h, w): resolution (an enlarged frame's noise is correlated
    over several reference pixels, so its low band keeps more of it)."""
    lows = np.empty_like(stack)
    low_valid = np.empty_like(valid)
    for i in range(stack.shape[0]):
        lows[i], low_valid[i] = masked_lowpass(stack[i], valid[i], band_sigma)
    low_valid &= valid
    factor = np.minimum(1.0, lowpass_noise_factor(band_sigma) / np.sqrt(res))
    low_sigma_map = np.median(sigma * factor[..., None], axis=0)
    glare = glare_scale_map(lows, low_valid, low_sigma_map, noise_excess_weight)
    return glare, low_valid.sum(axis=0) >= 2


def emg_composite(stack, valid, resolution, noise: FrameNoise, *, k=3.0, min_support=2,
                  glare_sigma=8.0, glare_fine_sigma=2.0, resolution_power=2.0,
                  glare_multiplier=1.0,
                  outlier_sigma=4.0, noise_excess_weight=1.0, detail_glare_multiplier=None,
                  lean_sigma=0.0, envelope: Callable = emg_envelope) -> Combined:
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
    ``envelope``: the function that solves it, :func:`emg_envelope` or one with its signature
    and results (a device kernel).

    **Glare bands** (``glare_sigma``, ``glare_fine_sigma``): the glare scale is the frames'
    spread above the lowest one that noise does not explain, and each band over-states it for
    its own reason. On a fine texture a narrow band spreads without any glare: an oblique
    frame's blur and a residual misalignment of 0.1 px both move a 2 px band of stone or print
    by more than its noise, and that, read as glare, made the envelope lean on a coat with none
    (mirror: -0.9 levels, docs/best.md). A wide band spreads a compact highlight over its
    neighbours. So the scale is measured on both and the smaller taken per pixel (the wide
    band alone where the fine one is 0 = off; the fine one where the wide band has fewer than
    two frames, near data edges).
    """
    seed = np.where(valid[..., None], stack, np.float32(np.inf)).min(axis=0)
    seed = np.where(np.isfinite(seed), seed, 0.0).astype(np.float32)
    sigma = np.sqrt(noise(seed))
    res = np.clip(resolution, 1e-3, 1.0).astype(np.float32)
    glare, defined = band_glare(stack, valid, sigma, res, glare_sigma, noise_excess_weight)
    if glare_fine_sigma > 0:
        fine, _ = band_glare(stack, valid, sigma, res, glare_fine_sigma, noise_excess_weight)
        glare = np.where(defined[..., None], np.minimum(glare, fine), fine)
    covered = valid.any(axis=0)
    weights = res ** np.float32(resolution_power)
    value = envelope(stack, valid, sigma, glare * np.float32(glare_multiplier), seed,
                     weights, outlier_sigma=outlier_sigma)
    if lean_sigma > 0:
        detail_multiplier = 1.0 if detail_glare_multiplier is None else detail_glare_multiplier
        detail = envelope(stack, valid, sigma, glare * np.float32(detail_multiplier),
                          seed, weights, outlier_sigma=outlier_sigma)
        value = split_lean(detail, value, covered, lean_sigma)
    value = np.where(covered[..., None], np.maximum(value, 0.0), 0.0).astype(np.float32)
    agree = (valid & (np.abs(stack - value[None]) <= k * np.sqrt(noise(value))).all(axis=3)
             ).sum(axis=0)
    return Combined(value, agree, covered)


def split_lean(detail: np.ndarray, leaning: np.ndarray, covered: np.ndarray,
               sigma: float) -> np.ndarray:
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


# --------------------------------------------------------------------------- geometry

def inverse_map(H: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Frame coordinates (qx, qy) of reference pixels (xs, ys) under ``H`` (frame -> reference),
    and the 2 x 2 Jacobian entries of that inverse map (a, b, c, d) = d(qx, qy)/d(x, y)."""
    G = np.linalg.inv(np.asarray(H, np.float64))
    G = G / G[2, 2]
    u = G[0, 0] * xs + G[0, 1] * ys + G[0, 2]
    v = G[1, 0] * xs + G[1, 1] * ys + G[1, 2]
    w = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    qx, qy = u / w, v / w
    a = (G[0, 0] - qx * G[2, 0]) / w
    b = (G[0, 1] - qx * G[2, 1]) / w
    c = (G[1, 0] - qy * G[2, 0]) / w
    d = (G[1, 1] - qy * G[2, 1]) / w
    return qx, qy, (a, b, c, d)


def warp_resolution(H: np.ndarray, width: int, rows: tuple[int, int]) -> np.ndarray:
    """Reference function: how well a frame resolves each reference pixel of ``rows`` = (r0, r1).

    The smallest singular value of the Jacobian of the reference -> frame map: the number of
    frame pixels along the reference's worst-resolved direction per reference pixel. Below 1 the
    warped frame is an enlargement there (blurred along that direction); the reference itself
    is 1 everywhere. float32 (r1 - r0, width).
    """
    ys, xs = np.mgrid[rows[0]:rows[1], 0:width].astype(np.float64)
    _, _, (a, b, c, d) = inverse_map(H, xs, ys)
    frob = a * a + b * b + c * c + d * d
    det = a * d - b * c
    disc = np.sqrt(np.maximum(frob * frob - 4 * det * det, 0.0))
    return np.sqrt(np.maximum((frob - disc) / 2.0, 0.0)).astype(np.float32)


# --------------------------------------------------------------------------- stage plumbing

@dataclass
class FramePlan:
    """One frame to composite: homography, per-channel gain, and its decoded linear pixels
    (kept only while the stack fits in one band)."""

    index: int
    H: np.ndarray
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    linear: np.ndarray | None = None


class BandLoader:
    """Warps the planned frames onto bands of reference rows, in linear radiance, vignetting
    and gain undone: the stack a band is combined from."""

    def __init__(self, capture: Capture, plans: list[FramePlan], tone: ToneCurve,
                 vignetting: float, keep_frames: bool, reapply_reference_vignette: bool = True):
        self.capture = capture
        self.plans = plans
        self.tone = tone
        self.vignetting = vignetting
        self.keep = keep_frames
        self.reapply = reapply_reference_vignette
        self.decodes = 0

    def linear(self, plan: FramePlan) -> np.ndarray:
        if plan.linear is not None:
            return plan.linear
        image = self.capture.load(plan.index)
        self.decodes += 1
        linear = self.tone.to_linear(image)
        if self.keep:
            plan.linear = linear
        return linear

    def band(self, r0: int, r1: int):
        """(stack (N, h, W, 3), valid (N, h, W), resolution (N, h, W)) for rows [r0, r1)."""
        cap = self.capture
        width, h = cap.width, r1 - r0
        n = len(self.plans)
        stack = np.empty((n, h, width, 3), np.float32)
        valid = np.empty((n, h, width), bool)
        resolution = np.empty((n, h, width), np.float32)
        shift = np.array([[1.0, 0, 0], [0, 1.0, -r0], [0, 0, 1.0]])
        ys, xs = np.mgrid[r0:r1, 0:width].astype(np.float64)
        v_ref = (vignette_at(xs, ys, cap.width, cap.height, self.vignetting) if self.reapply
                 else np.ones(xs.shape, np.float32))
        for k, plan in enumerate(self.plans):
            warped, ok = warp_to_reference(self.linear(plan), shift @ plan.H, (width, h))
            if self.vignetting:
                qx, qy, _ = inverse_map(plan.H, xs, ys)
                v_frame = vignette_at(qx, qy, cap.width, cap.height, self.vignetting)
                warped *= (v_ref / np.maximum(v_frame, 1e-3))[..., None]
            warped /= plan.gain.astype(np.float32)
            stack[k], valid[k] = warped, ok
            resolution[k] = warp_resolution(plan.H, width, (r0, r1))
        return stack, valid, resolution


def band_rows(height: int, width: int, frames: int, memory_mb: float,
              halo: int) -> int:
    """Rows per band so the band's stack and temporaries stay under ``memory_mb``."""
    per_row = frames * width * 3 * 4 * TEMPORARIES
    rows = int(memory_mb * 2 ** 20 // max(per_row, 1)) - 2 * halo
    return max(16, min(height, rows))


class RobustMinCompositor(Stage):
    """Noise-aware lower envelope with exposure, vignetting and resolution awareness."""

    name = "compositor.robust_min"
    summary = ("noise-aware lower envelope in linear radiance (exposure-compensated, "
               "resolution-aware two-band), with a confidence map")
    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores}
    outputs = {"diffuse": Image, "confidence": Image, "diffuse_flat": Image}
    params = (
        Param("k", "float", 3.0, "agreement tolerance in noise sd: a frame agrees with the "
              "value (confidence) within it; window/two_band also average within it",
              minimum=0.5),
        Param("iterations", "int", 2, "window/two_band: re-centring passes of the mean",
              minimum=1),
        Param("min_support", "int", 2, "pixels where fewer frames agree are unconfirmed; "
              "window/two_band: a lowest value needs this many frames to be trusted",
              minimum=1),
        Param("noise", "str", "auto", "noise model: sensor (capture.yaml metadata.sensor), "
              "data (estimated from the frames' spread), auto (sensor when given, the larger "
              "of both for JPEG, data otherwise)", choices=("auto", "sensor", "data")),
        Param("noise_scale", "float", 1.0, "multiply the noise sd by this", minimum=0.01),
        Param("exposure", "bool", False, "estimate and divide out each frame's per-channel gain "
              "relative to the reference (for captures whose exposure was not locked)"),
        Param("gain_method", "str", "contrast", "how gains are measured: contrast (band-pass "
              "ratio: blind to the smooth glare a coat adds) or ratio (median linear ratio)",
              choices=("contrast", "ratio")),
        Param("min_gain_correction", "float", 0.06, "gains closer to 1 than this in every "
              "channel are not applied (glare, blur and highlight edges bias the estimate by "
              "up to ~5 percent)", minimum=0.0),
        Param("vignetting", "bool", True, "undo the vignetting given in metadata.sensor"),
        Param("vignetting_output", "str", "reference", "diffuse with vignetting undone: "
              "reference (re-apply the reference frame's, as diffuse_reference records it) or "
              "none (flat, as diffuse_texture is); diffuse_flat is always flat",
              choices=("reference", "none")),
        Param("method", "str", "emg", "emg: maximum likelihood under noise plus exponential "
              "glare, samples weighted by resolution; two_band: low band from the least-glare "
              "frames, high band from the best-resolved clean ones; window: mean of the samples "
              "within k sd of the lowest cluster", choices=("emg", "two_band", "window")),
        Param("glare_multiplier", "float", 3.0, "emg: scale the glare estimated from the "
              "low bands by this (larger: closer to the minimum)", minimum=0.01),
        Param("lean_sigma_px", "float", 6.0, "emg: keep only the smooth part (Gaussian sd, "
              "reference pixels) of the glare_multiplier lean; the detail comes from the "
              "envelope with detail_glare_multiplier (less noise); 0 = the leaning envelope "
              "alone", minimum=0.0),
        Param("detail_glare_multiplier", "float", 1.0, "emg with lean_sigma_px > 0: glare "
              "multiplier of the envelope that gives the detail", minimum=0.01),
        Param("noise_excess_weight", "float", 1.0, "emg: how much of the spread that noise "
              "alone gives the low bands is taken off the glare estimate (0..1; below 1 the "
              "leftover noise reads as glare and the envelope leans further)", minimum=0.0,
              maximum=1.0),
        Param("glare_sigma_px", "float", 8.0, "emg: Gaussian sd of the bands the glare scale is "
              "measured on, reference pixels (coarse: an oblique frame's blur and residual "
              "misalignment of fine texture must not read as glare)", minimum=0.3),
        Param("glare_fine_sigma_px", "float", 2.0, "emg: the glare scale is also measured on "
              "bands of this sd and the smaller taken per pixel (a wide band spreads compact "
              "highlights); 0 = the wide band alone", minimum=0.0),
        Param("outlier_sigma", "float", 4.0, "emg: samples this many sd below the estimate "
              "count as outliers (seams, dead pixels)", minimum=1.0),
        Param("low_sigma_px", "float", 2.0, "two_band: Gaussian sd of the low band, reference "
              "pixels", minimum=0.3),
        Param("k_low", "float", 1.0, "low band: samples within k_low low-band noise sd of "
              "the lowest are averaged (small: take the least-glare frame)", minimum=0.1),
        Param("glare_tolerance", "float", 0.1, "high band: frames whose low band is within "
              "max(k sd, this fraction of the value) of the chosen low band contribute",
              minimum=0.0),
        Param("glare_extrapolation", "float", 0.0, "low band: subtract this times the gap "
              "between the two lowest frames (the glare left in the least-glare frame, "
              "extrapolated to none); 0 = off", minimum=0.0, maximum=2.0),
        Param("resolution_power", "float", 2.0, "high-band weight = resolution^power "
              "(resolution: frame pixels per reference pixel, at most 1)", minimum=0.0),
        Param("tone_curve", "str", "auto", "frames' encoding: srgb, linear, or auto (sensor "
              "block, else linear for float frames)", choices=("auto", "srgb", "linear")),
        Param("memory_mb", "float", 1024.0, "memory for the stacked band of frames", minimum=16),
    )
    version = "3"

    def run(self, ctx: StageContext, capture: Capture, alignment: Alignment, scores: Scores):
        p = ctx.params
        order, skipped = frames_to_use(capture, alignment, scores)
        tone = tone_curve_for(capture.metadata, capture.bit_depth, p["tone_curve"])
        sensor = (capture.metadata or {}).get("sensor") or {}
        vignetting = float(sensor.get("vignetting") or 0.0) if p["vignetting"] else 0.0
        reference = capture.load(capture.reference)
        ref_linear = tone.to_linear(reference)
        plans: list[FramePlan] = []
        for i in order:
            if i == capture.reference:
                plans.append(FramePlan(i, np.eye(3), linear=ref_linear))
                continue
            image, reason = capture.try_load(i)
            if image is None:
                skipped[i] = reason
                continue
            plans.append(FramePlan(i, np.asarray(alignment.homographies[i], np.float64)))
        band_sigma = (max(p["glare_sigma_px"], p["glare_fine_sigma_px"]) if p["method"] == "emg"
                      else p["low_sigma_px"])
        halo = int(math.ceil(3 * band_sigma)) + 2 if p["method"] != "window" else 0
        if p["method"] == "emg" and p["lean_sigma_px"] > 0:
            halo += int(math.ceil(4 * p["lean_sigma_px"]))
        rows = band_rows(capture.height, capture.width, len(plans), p["memory_mb"], halo)
        loader = BandLoader(capture, plans, tone, vignetting, keep_frames=rows >= capture.height,
                            reapply_reference_vignette=p["vignetting_output"] == "reference")
        gains_info = self._gains(ctx, loader, plans, ref_linear, capture, p)
        model = self._noise(ctx, capture, loader, tone, p, rows)
        noise = FrameNoise(model, np.array([pl.gain for pl in plans]))
        value = np.zeros((capture.height, capture.width, 3), np.float32)
        agree = np.zeros((capture.height, capture.width), np.int32)
        covered = np.zeros((capture.height, capture.width), bool)
        effective = np.zeros((capture.height, capture.width), np.float32)
        envelope = self.emg_envelope_function(ctx, capture) if p["method"] == "emg" else None
        bands = list(range(0, capture.height, rows))
        for r0 in ctx.progress(bands, len(bands), f"{ctx.stage_id}: bands"):
            r1 = min(capture.height, r0 + rows)
            a0, a1 = max(0, r0 - halo), min(capture.height, r1 + halo)
            stack, valid, resolution = loader.band(a0, a1)
            if p["method"] == "emg":
                result = emg_composite(stack, valid, resolution, noise, k=p["k"],
                                       min_support=p["min_support"],
                                       glare_sigma=p["glare_sigma_px"],
                                       glare_fine_sigma=p["glare_fine_sigma_px"],
                                       resolution_power=p["resolution_power"],
                                       glare_multiplier=p["glare_multiplier"],
                                       outlier_sigma=p["outlier_sigma"],
                                       noise_excess_weight=p["noise_excess_weight"],
                                       detail_glare_multiplier=p["detail_glare_multiplier"],
                                       lean_sigma=p["lean_sigma_px"], envelope=envelope)
            elif p["method"] == "two_band":
                result = two_band_composite(stack, valid, resolution, noise, k=p["k"],
                                            iterations=p["iterations"],
                                            min_support=p["min_support"],
                                            low_sigma=p["low_sigma_px"],
                                            resolution_power=p["resolution_power"],
                                            k_low=p["k_low"],
                                            glare_tolerance=p["glare_tolerance"],
                                            glare_extrapolation=p["glare_extrapolation"])
            else:
                result = single_band_composite(stack, valid, noise, k=p["k"],
                                               iterations=p["iterations"],
                                               min_support=p["min_support"])
            inner = slice(r0 - a0, r0 - a0 + (r1 - r0))
            value[r0:r1] = result.value[inner]
            agree[r0:r1] = result.agree[inner]
            covered[r0:r1] = result.covered[inner]
            if result.high_band_frames is not None:
                effective[r0:r1] = result.high_band_frames[inner]
        image = np.clip(tone.from_linear(value), 0.0, 1.0).astype(np.float32)
        image[~covered] = 0.0
        flat = image
        if vignetting and p["vignetting_output"] == "reference":
            ys, xs = np.mgrid[0:capture.height, 0:capture.width]
            v_ref = vignette_at(xs, ys, capture.width, capture.height, vignetting)
            flat = np.clip(tone.from_linear(value / np.maximum(v_ref, 1e-3)[..., None]),
                           0.0, 1.0).astype(np.float32)
            flat[~covered] = 0.0
        used = [pl.index for pl in plans]
        for i, reason in sorted(skipped.items()):
            ctx.warn(f"frame {i} not composited: {reason}")
        confidence = np.clip(agree / max(1, len(plans)), 0.0, 1.0).astype(np.float32)
        unconfirmed = covered & (agree < min(p["min_support"], len(plans)))
        ctx.record.update(composite_record(image, covered, reference, used, skipped))
        ctx.record.update({
            "noise_model": model.info(), "gains": gains_info,
            "vignetting_undone": vignetting, "method": p["method"],
            "bands": len(bands), "band_rows": rows, "frame_decodes": loader.decodes,
            "stack_mb_per_band": round(len(plans) * min(rows + 2 * halo, capture.height)
                                       * capture.width * 3 * 4 / 2 ** 20, 2),
            "confidence_mean": float(confidence[covered].mean()) if covered.any() else 0.0,
            "agreeing_frames_median": float(np.median(agree[covered])) if covered.any() else 0,
            "unconfirmed_fraction": float(unconfirmed.mean()),
        })
        if p["method"] == "two_band" and covered.any():
            ctx.record["high_band_effective_frames_median"] = float(np.median(
                effective[covered]))
        if ctx.debug_enabled:
            ctx.debug("composite", image)
            picture = np.repeat(confidence[..., None], 3, axis=2)
            picture[unconfirmed] = (0.0, 0.0, 1.0)
            ctx.debug("confidence", picture)
        info = {"compositor": self.name, "frames_used": used}
        conf_image = Image(pixels=np.repeat(confidence[..., None], 3, axis=2), valid=covered,
                           info={"frames_used": len(plans), "min_support": p["min_support"]})
        flat_info = dict(info, vignetting="none" if vignetting else "none given")
        info["vignetting"] = ("reference" if vignetting and p["vignetting_output"] == "reference"
                              else flat_info["vignetting"])
        return {"diffuse": Image(pixels=image, valid=covered, info=info),
                "diffuse_flat": Image(pixels=flat, valid=covered, info=flat_info),
                "confidence": conf_image}

    def emg_envelope_function(self, ctx: StageContext, capture: Capture) -> Callable:
        """The solver of ``method: emg``'s envelope, asked once per run: :func:`emg_envelope`
        (a subclass returns a faster one with the same signature and results)."""
        return emg_envelope

    def _gains(self, ctx, loader: BandLoader, plans, ref_linear, capture, p) -> dict:
        info: dict = {}
        if not p["exposure"]:
            return info
        method, min_correction = p["gain_method"], p["min_gain_correction"]
        for plan in plans:
            if plan.index == capture.reference:
                continue
            linear = loader.linear(plan)
            if loader.vignetting:
                h, w = linear.shape[:2]
                ys, xs = np.mgrid[0:h, 0:w]
                linear = linear / vignette_at(xs, ys, w, h, loader.vignetting)[..., None]
                reference = ref_linear / vignette_at(xs, ys, w, h, loader.vignetting)[..., None]
            else:
                reference = ref_linear
            estimate = frame_gain(linear, plan.H, reference, method=method)
            entry = estimate.info()
            spread = float(np.nanmean(estimate.spread)) if estimate.spread else float("nan")
            deviation = float(np.max(np.abs(estimate.gain - 1.0)))
            if not np.isfinite(spread) or spread > MAX_GAIN_SPREAD:
                entry["applied"] = "no: unreliable (ratio spread above %g)" % MAX_GAIN_SPREAD
            elif deviation < min_correction:
                entry["applied"] = f"no: within min_gain_correction {min_correction:g}"
            else:
                plan.gain = estimate.gain
                entry["applied"] = "yes"
            info[str(plan.index)] = entry
        return info

    def _noise(self, ctx, capture, loader, tone, p, rows) -> NoiseModel:
        from_sensor = sensor_noise(capture.metadata, capture.bit_depth, tone)
        sensor = (capture.metadata or {}).get("sensor") or {}
        jpeg = sensor.get("jpeg_quality") is not None or any(
            f.path.suffix.lower() in (".jpg", ".jpeg") for f in capture.frames[:1])
        want_data = p["noise"] == "data" or from_sensor is None or (p["noise"] == "auto" and jpeg)
        if p["noise"] == "sensor" and from_sensor is None:
            raise StageError("noise: sensor but capture.yaml has no metadata.sensor block",
                             path=capture.yaml_path, fix="use noise: auto or data")
        model = from_sensor
        if want_data and p["noise"] != "sensor":
            r0 = max(0, capture.height // 2 - rows // 2)
            stack, valid, _ = loader.band(r0, min(capture.height, r0 + rows))
            measured = estimate_noise(stack, valid, tone, capture.bit_depth)
            del stack, valid
            if measured is None and from_sensor is None:
                ctx.warn("too few frames to estimate the noise; assuming 1 level of 8 bits")
                measured = NoiseModel(0.0, 0.0, (1 / 255) ** 2, tone, "assumed")
            if measured is not None:
                model = (NoiseModel(measured.read_noise, measured.shot_noise, measured.quant,
                                    tone, "sensor+data", floor=from_sensor)
                         if from_sensor is not None and p["noise"] == "auto" else measured)
        scale = p["noise_scale"]
        if scale != 1.0:
            model = NoiseModel(model.read_noise * scale, model.shot_noise * scale ** 2,
                               model.quant * scale ** 2, model.tone, model.source + "*scale",
                               None if model.floor is None else NoiseModel(
                                   model.floor.read_noise * scale,
                                   model.floor.shot_noise * scale ** 2,
                                   model.floor.quant * scale ** 2, model.tone, model.floor.source))
        return model


__all__ = ["RobustMinCompositor", "NoiseModel", "FrameNoise", "sensor_noise", "estimate_noise",
           "robust_envelope", "single_band_composite", "two_band_composite", "masked_lowpass",
           "warp_resolution", "inverse_map", "band_rows", "quantisation_variance",
           "lowpass_noise_factor", "glare_scale_map", "emg_envelope", "emg_composite",
           "noise_excess_factor", "split_lean", "BandLoader", "FramePlan", "Combined"]
