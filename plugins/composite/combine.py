"""How the robust compositor (:mod:`.robust`) combines the frames: its configuration, one band
of rows at a time (:func:`combine_band`), the bands into one image (:func:`composite_bands`), the
encoding of its outputs and the record of its confidence map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from difftex.capture import Capture
from difftex.stage import StageContext

from .agree import combine_agreeing, least_glare_frames
from .bands import BandLoader, band_halo
from .emg import emg_composite
from .envelope import Combined, single_band_composite, two_band_composite
from .exposure import ToneCurve, vignette_at
from .noise_model import FrameNoise


@dataclass(frozen=True)
class RobustConfig:
    """The stage's parameters, typed (see :attr:`RobustMinCompositor.params` for each)."""

    k: float
    iterations: int
    min_support: int
    noise: str
    noise_channels: str
    noise_scale: float
    exposure: bool
    gain_method: str
    min_gain_correction: float
    vignetting: bool
    vignetting_output: str
    method: str
    glare_multiplier: float
    lean_sigma_px: float
    detail_glare_multiplier: float
    noise_excess_weight: float
    glare_sigma_px: float
    glare_fine_sigma_px: float
    outlier_sigma: float
    low_sigma_px: float
    k_low: float
    glare_tolerance: float
    glare_extrapolation: float
    resolution_power: float
    tone_curve: str
    memory_mb: float
    kernel: str
    select_sigma_px: float
    select_tolerance: float
    select_shift_px: float
    agree_seed: str
    lean_noise: str
    lean_noise_stride: int
    region: str

    @classmethod
    def from_params(cls, params) -> RobustConfig:
        """The config of a stage's validated params (extra ones, such as OpenCL's, ignored)."""
        return cls(**{f.name: params[f.name] for f in fields(cls)})

    @property
    def halo(self) -> int:
        """Rows read around each band (:func:`~.bands.band_halo`; ``agree`` works per pixel
        and needs none, or 3 sd of its selection band)."""
        if self.method == "agree":
            return int(math.ceil(3 * self.select_sigma_px)) + 2 if self.select_sigma_px > 0 else 0
        return band_halo(
            self.method,
            self.glare_sigma_px,
            self.glare_fine_sigma_px,
            self.low_sigma_px,
            self.lean_sigma_px,
        )


def combine_band(
    stack: np.ndarray,
    valid: np.ndarray,
    resolution: np.ndarray,
    noise: FrameNoise,
    config: RobustConfig,
    envelope: Callable | None,
    keep: tuple[int, int] | None = None,
    origin: tuple[int, int] = (0, 0),
    seed: int = 0,
) -> Combined:
    """One band's stack combined by ``config.method``; ``envelope`` solves ``emg``'s.
    ``keep``: the band's rows the caller keeps (``emg`` solves its envelope only there and
    where the split lean needs it; other rows may be left 0); None: all. ``origin``: the
    band's (row, column) in the reference and ``seed`` the stage's: the noise draws of
    ``lean_noise_stride`` depend on them only."""
    if config.method == "emg":
        return emg_composite(
            stack,
            valid,
            resolution,
            noise,
            k=config.k,
            min_support=config.min_support,
            glare_sigma=config.glare_sigma_px,
            glare_fine_sigma=config.glare_fine_sigma_px,
            resolution_power=config.resolution_power,
            glare_multiplier=config.glare_multiplier,
            outlier_sigma=config.outlier_sigma,
            noise_excess_weight=config.noise_excess_weight,
            detail_glare_multiplier=config.detail_glare_multiplier,
            lean_sigma=config.lean_sigma_px,
            envelope=envelope,
            keep=keep,
            lean_noise=config.lean_noise,
            lean_noise_stride=config.lean_noise_stride,
            origin=origin,
            noise_seed=seed,
        )
    if config.method == "agree":
        return agree_composite(
            stack,
            valid,
            resolution,
            noise,
            k=config.k,
            iterations=config.iterations,
            resolution_power=config.resolution_power,
            min_support=config.min_support,
            select_sigma=config.select_sigma_px,
            select_tolerance=config.select_tolerance,
            select_shift=config.select_shift_px,
            seed=config.agree_seed,
        )
    if config.method == "two_band":
        return two_band_composite(
            stack,
            valid,
            resolution,
            noise,
            k=config.k,
            iterations=config.iterations,
            min_support=config.min_support,
            low_sigma=config.low_sigma_px,
            resolution_power=config.resolution_power,
            k_low=config.k_low,
            glare_tolerance=config.glare_tolerance,
            glare_extrapolation=config.glare_extrapolation,
        )
    return single_band_composite(
        stack,
        valid,
        noise,
        k=config.k,
        iterations=config.iterations,
        min_support=config.min_support,
    )


def agree_composite(
    stack: np.ndarray,
    valid: np.ndarray,
    resolution: np.ndarray,
    noise: FrameNoise,
    *,
    k: float = 2.0,
    iterations: int = 3,
    resolution_power: float = 2.0,
    min_support: int = 2,
    select_sigma: float = 0.0,
    select_tolerance: float = 0.5,
    select_shift: float = 0.5,
    seed: str = "lowest",
) -> Combined:
    """``method: agree``: :func:`~.agree.combine_agreeing` with each sample weighted by
    ``min(resolution, 1) ** resolution_power`` (as ``emg`` and ``two_band`` weight it); a
    frame *agrees* when it was combined. A lowest sample whose window keeps fewer than
    ``min_support`` frames is passed over for the next (up to 3): on real captures a lone dark
    sample is mostly a misaligned edge (a grout line one frame puts a pixel off), not the one
    glare-free view. With ``select_sigma`` > 0 only the frames with about the least smooth glare
    there take part (:func:`~.agree.least_glare_frames`, ``select_tolerance`` sd, residual
    misalignment ``select_shift`` px)."""
    res = np.clip(resolution, 1e-3, 1.0).astype(np.float32)
    weights = res ** np.float32(resolution_power)
    use = valid
    if select_sigma > 0:
        use = least_glare_frames(
            stack, valid, res, noise, select_sigma, select_tolerance, k=k, shift_px=select_shift
        )
    value, support = combine_agreeing(
        stack,
        use,
        weights,
        noise,
        k=k,
        iterations=iterations,
        min_support=min_support,
        seed=seed,
    )
    return Combined(value, support, valid.any(axis=0))


def composite_bands(
    ctx: StageContext,
    loader: BandLoader,
    noise: FrameNoise,
    config: RobustConfig,
    rows: int,
    envelope: Callable | None,
    window: tuple[int, int, int, int] | None = None,
) -> tuple[Combined, int]:
    """The reference image combined in bands of ``rows`` rows (each read with its halo, only
    its own rows kept); returns the result (``high_band_frames`` 0 outside ``two_band``) and
    the number of bands.

    ``window`` = (x0, y0, x1, y1): only that box is combined (read with the halo on every
    side, so that its low bands are the whole image's); the rest of the result is 0 and not
    covered, for the caller to fill."""
    height, width = loader.capture.height, loader.capture.width
    x0, y0, x1, y1 = window if window is not None else (0, 0, width, height)
    halo = config.halo
    whole = Combined(
        np.zeros((height, width, 3), np.float32),
        np.zeros((height, width), np.int32),
        np.zeros((height, width), bool),
        np.zeros((height, width), np.float32),
    )
    c0, c1 = max(0, x0 - halo), min(width, x1 + halo)
    cols = slice(x0 - c0, x0 - c0 + (x1 - x0))
    bands = list(range(y0, y1, rows))
    for r0 in ctx.progress(bands, len(bands), f"{ctx.stage_id}: bands"):
        r1 = min(y1, r0 + rows)
        a0, a1 = max(0, r0 - halo), min(height, r1 + halo)
        inner = slice(r0 - a0, r0 - a0 + (r1 - r0))
        result = combine_band(
            *loader.band(a0, a1, c0, c1),
            noise,
            config,
            envelope,
            keep=(inner.start, inner.stop),
            origin=(a0, c0),
            seed=ctx.stage_seed(),
        )
        whole.value[r0:r1, x0:x1] = result.value[inner, cols]
        whole.agree[r0:r1, x0:x1] = result.agree[inner, cols]
        whole.covered[r0:r1, x0:x1] = result.covered[inner, cols]
        if result.high_band_frames is not None:
            whole.high_band_frames[r0:r1, x0:x1] = result.high_band_frames[inner, cols]
    return whole, len(bands)


def fill_outside_window(
    whole: Combined,
    window: tuple[int, int, int, int],
    value: np.ndarray,
    agree: np.ndarray,
    covered: np.ndarray,
) -> None:
    """Put ``value``, ``agree`` and ``covered`` (:meth:`~.bands.BandLoader.low_mean`) into
    ``whole`` outside ``window`` (x0, y0, x1, y1), in place."""
    x0, y0, x1, y1 = window
    outside = np.ones(covered.shape, bool)
    outside[y0:y1, x0:x1] = False
    whole.value[outside] = value[outside]
    whole.agree[outside] = agree[outside]
    whole.covered[outside] = covered[outside]


def encode_outputs(
    tone: ToneCurve,
    value: np.ndarray,
    covered: np.ndarray,
    vignetting: float,
    vignetting_output: str,
) -> tuple[np.ndarray, np.ndarray]:
    """``(diffuse, diffuse_flat)`` encoded with ``tone``, 0 where no frame covers: the flat one
    has the reference's vignetting divided out of the linear value when ``diffuse`` keeps it."""
    image = np.clip(tone.from_linear(value), 0.0, 1.0).astype(np.float32)
    image[~covered] = 0.0
    flat = image
    if vignetting and vignetting_output == "reference":
        height, width = covered.shape
        ys, xs = np.mgrid[0:height, 0:width]
        v_ref = vignette_at(xs, ys, width, height, vignetting)
        flat = np.clip(
            tone.from_linear(value / np.maximum(v_ref, 1e-3)[..., None]), 0.0, 1.0
        ).astype(np.float32)
        flat[~covered] = 0.0
    return image, flat


def sensor_vignetting(capture: Capture) -> float:
    """The vignetting strength of the capture's ``metadata.sensor`` block (0 when none)."""
    sensor = (capture.metadata or {}).get("sensor") or {}
    return float(sensor.get("vignetting") or 0.0)


def confidence_record(
    whole: Combined,
    confidence: np.ndarray,
    unconfirmed: np.ndarray,
    method: str,
    assessed: np.ndarray | None = None,
) -> dict:
    """The record's agreement figures: mean confidence, median agreeing frames, the unconfirmed
    fraction and, for ``two_band``, the median effective number of high-band frames; over the
    covered pixels of ``assessed`` (the combined window; default everywhere)."""
    covered = whole.covered if assessed is None else whole.covered & assessed
    record = {
        "confidence_mean": float(confidence[covered].mean()) if covered.any() else 0.0,
        "agreeing_frames_median": float(np.median(whole.agree[covered])) if covered.any() else 0,
        "unconfirmed_fraction": float(
            unconfirmed.mean() if assessed is None else unconfirmed[assessed].mean()
        ),
    }
    if method == "two_band" and covered.any():
        record["high_band_effective_frames_median"] = float(
            np.median(whole.high_band_frames[covered])
        )
    return record
