"""The noise model of ``compositor.robust_min``: how far apart two honest samples of the same
diffuse value may lie, which every consistency test and every envelope of the stage needs.

Variance ``shot * x + read^2 + quant * slope(x)^2`` for the linear signal x (1 = clipping),
where ``slope`` maps an encoded step to linear and ``quant`` is the encoded quantisation
(step^2 / 12) plus, for JPEG, compression error (:class:`NoiseModel`). With ``noise: auto`` it
comes from the capture's ``metadata.sensor`` (``read_noise``, ``shot_noise``, ``bit_depth``)
when present; it is estimated from the data (:func:`estimate_noise`: per-pixel MAD across the
frames, binned by level, fitted by non-negative least squares) when it is not, and for JPEG
frames the larger of the two is used at each level (:func:`capture_noise`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from difftex.capture import Capture
from difftex.errors import StageError

from .exposure import ToneCurve

MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class NoiseModel:
    """Variance of one linear sample: ``shot * x + read^2 + quant * slope(x)^2``."""

    read_noise: float
    shot_noise: float
    quant: float  # encoded-domain variance (quantisation, compression)
    tone: ToneCurve = ToneCurve("srgb")
    source: str = "sensor"
    floor: NoiseModel | None = None  # take the larger variance of self and floor
    #: variance multiplier per colour channel (BGR), or None for one noise in every channel.
    #: JPEG codes chroma coarser than luma, and blue (Y + 1.77 Cb) carries the most of it: on
    #: the JPEG q90 glazed tiles blue's spread is 1.5-2x green's (:func:`fit_noise`)
    channel_scale: tuple[float, ...] | None = None
    #: per channel, the noise the frames' low bands keep relative to the least inflated
    #: channel's (:mod:`.low_band_noise`; None: the same in every channel)
    low_band_scale: tuple[float, ...] | None = None

    def variance(self, linear: np.ndarray) -> np.ndarray:
        """Variance of a sample of value ``linear``; an array of two or more dimensions whose
        last axis has one entry per channel gets :attr:`channel_scale` (a 1-D array is levels)."""
        x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
        slope = self.tone.slope(x)
        var = (
            np.float32(self.shot_noise) * x
            + np.float32(self.read_noise**2)
            + np.float32(self.quant) * slope * slope
        )
        if self.channel_scale is not None and x.ndim >= 2:
            if x.shape[-1] == len(self.channel_scale):
                var = var * np.asarray(self.channel_scale, np.float32)
        if self.floor is not None:
            var = np.maximum(var, self.floor.variance(x))
        return var.astype(np.float32)

    def sigma_levels(self, linear: float = 0.18) -> float:
        """The noise at ``linear`` in 8-bit levels of the encoded value (for the record)."""
        x = np.float32(linear)
        return float(
            np.sqrt(self.variance(np.array([x]))[0]) / self.tone.slope(np.array([x]))[0] * 255.0
        )

    def info(self) -> dict:
        out = {
            "source": self.source,
            "read_noise": float(self.read_noise),
            "shot_noise": float(self.shot_noise),
            "quant": float(self.quant),
            "tone_curve": self.tone.name,
            "sigma_levels_at_0.18": round(self.sigma_levels(0.18), 4),
            "sigma_levels_at_0.03": round(self.sigma_levels(0.03), 4),
        }
        if self.channel_scale is not None:
            out["channel_scale"] = [round(float(c), 4) for c in self.channel_scale]
        if self.low_band_scale is not None:
            out["low_band_scale"] = [round(float(c), 4) for c in self.low_band_scale]
        if self.floor is not None:
            out["floor"] = self.floor.info()
        return out

    def scaled(self, scale: float) -> NoiseModel:
        """This model with every sd multiplied by ``scale`` (variances by ``scale^2``); the floor
        is scaled alike and keeps this model's tone curve."""
        floor = (
            None
            if self.floor is None
            else NoiseModel(
                self.floor.read_noise * scale,
                self.floor.shot_noise * scale**2,
                self.floor.quant * scale**2,
                self.tone,
                self.floor.source,
            )
        )
        return NoiseModel(
            self.read_noise * scale,
            self.shot_noise * scale**2,
            self.quant * scale**2,
            self.tone,
            self.source + "*scale",
            floor,
            self.channel_scale,
            self.low_band_scale,
        )


def quantisation_variance(bit_depth: int) -> float:
    """Encoded-domain variance of rounding to ``bit_depth`` bits (0 for float frames)."""
    if bit_depth >= 32:
        return 0.0
    step = 1.0 / (2**bit_depth - 1)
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
    return NoiseModel(
        float(read) / white, float(shot) / white, quantisation_variance(bits), tone, "sensor"
    )


def estimate_noise(
    stack: np.ndarray,
    valid: np.ndarray,
    tone: ToneCurve,
    bit_depth: int,
    bins: int = 16,
    min_frames: int = 4,
) -> NoiseModel | None:
    """Reference function: a noise model fitted to the spread of aligned linear samples.

    ``stack`` (N, H, W, 3) linear, ``valid`` (N, H, W). For every pixel-channel seen by at least
    ``min_frames`` frames, the MAD about the median (x 1.4826) is a highlight-robust estimate of
    one sample's sd (a highlight raises a minority of samples). Pixels are binned by their median
    level (quantiles); each bin's median sd squared is one point of ``variance(x)``, and
    ``a x + b + c slope(x)^2`` is fitted by non-negative least squares. Texture that small
    misalignments or blur disturb raises the spread; that is the spread the consistency test
    must tolerate, so it is kept. Returns None with too few samples.
    """
    med, mad = column_spread(stack, valid, min_frames)
    return fit_noise(med, mad, tone, bit_depth, bins)


def column_spread(
    stack: np.ndarray, valid: np.ndarray, min_frames: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimate_noise`'s per-pixel part: ``(median, MAD sd)`` (P, 3) of the samples of
    every pixel seen by at least ``min_frames`` frames, in row-major pixel order, so that the
    parts of consecutive row bands, concatenated, are those of the bands together."""
    n = valid.sum(axis=0)
    use = n >= min_frames
    if not use.any():
        empty = np.zeros((0, stack.shape[-1]), stack.dtype)
        return empty, empty.copy()
    data = np.where(valid[..., None], stack, np.nan)[:, use]  # (N, P, 3)
    count = np.broadcast_to(n[use][:, None], data.shape[1:])  # valid samples per column
    med = nanmedian_of_columns(data, count)
    mad = nanmedian_of_columns(np.abs(data - med[None]), count) * MAD_TO_SIGMA
    return med, mad


def fit_noise(
    med: np.ndarray,
    mad: np.ndarray,
    tone: ToneCurve,
    bit_depth: int,
    bins: int = 16,
    per_channel: bool = False,
) -> NoiseModel | None:
    """:func:`estimate_noise`'s fit to the pixels' ``(median, MAD sd)`` (:func:`column_spread`);
    None with too few pixels. ``per_channel``: also each channel's scale
    (:func:`channel_scale`)."""
    from scipy.optimize import nnls

    if med.shape[0] < bins * 20:
        return None
    channels = med.shape[1] if med.ndim == 2 else 1
    chan = np.broadcast_to(np.arange(channels), med.shape).ravel()
    med, mad = med.ravel(), mad.ravel()
    # MAD of n samples under-estimates sd slightly for small n; finite-sample factor
    finite = np.isfinite(med) & np.isfinite(mad) & (med < 0.95)
    med, mad, chan = med[finite], mad[finite], chan[finite]
    if med.size < bins * 20:
        return None
    edges = np.quantile(med, np.linspace(0, 1, bins + 1))
    xs, vs, sels = [], [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (med >= lo) & (med <= hi)
        if sel.sum() < 20:
            continue
        xs.append(float(np.median(med[sel])))
        vs.append(float(np.median(mad[sel])) ** 2)
        sels.append(sel)
    if len(xs) < 3:
        return None
    x = np.array(xs)
    slope = tone.slope(x.astype(np.float32)).astype(np.float64)
    design = np.column_stack([x, np.ones_like(x), slope**2])
    weights = 1.0 / np.maximum(np.array(vs), 1e-12)  # relative error per bin
    coef, _ = nnls(design * weights[:, None] ** 0.5, np.array(vs) * weights**0.5)
    shot, read2, quant = (float(c) for c in coef)
    model = NoiseModel(
        math.sqrt(read2), shot, max(quant, quantisation_variance(bit_depth)), tone, "data"
    )
    if channels < 2 or not per_channel:
        return model
    return replace(model, channel_scale=channel_scale(model, med, mad, chan, sels, channels))


def channel_scale(
    model: NoiseModel,
    med: np.ndarray,
    mad: np.ndarray,
    chan: np.ndarray,
    sels: list[np.ndarray],
    channels: int,
) -> tuple[float, ...] | None:
    """Per channel, the median over :func:`fit_noise`'s level bins of the channel's own binned
    variance over the pooled fit's there: the pooled model times it is each channel's noise.

    Why: one model for all channels sits between them; where the channels differ (JPEG's
    chroma), the noisiest channel's spread then reads as glare and its envelope leans low
    (blue -1.5 levels on the glazed tiles' train seed). None when a channel has too few bins."""
    ratios = []
    for c in range(channels):
        per_bin = []
        for sel in sels:
            part = sel & (chan == c)
            if part.sum() < 20:
                continue
            x = np.array([np.median(med[part])], np.float32)
            per_bin.append(float(np.median(mad[part])) ** 2 / max(model.variance(x)[0], 1e-12))
        if len(per_bin) < 3:
            return None
        ratios.append(float(np.median(per_bin)))
    return tuple(ratios)


def nanmedian_of_columns(data: np.ndarray, count: np.ndarray) -> np.ndarray:
    """``np.nanmedian(data, axis=0)``, bit for bit, for ``data`` whose column ``j`` holds
    ``count[j]`` numbers and NaN elsewhere (NaN where it holds none, without a warning).

    Why: for fewer than 600 rows numpy takes a masked array's median, which sorts through
    ``np.ma`` (5 of the 7 s of a 5 MP capture's noise estimate); here one plain sort puts the
    NaNs last and the middle numbers are read off by ``count``, summed and halved in the
    data's type as ``np.ma.median`` does."""
    ordered = np.sort(data, axis=0)
    count = np.asarray(count)
    high = count // 2
    low = np.where(count % 2 == 1, high, np.maximum(high - 1, 0))
    pair = np.take_along_axis(ordered, np.stack([low, high]), 0)
    median = pair[0] + pair[1]
    median /= 2  # exact
    return median


class FrameNoise:
    """Per-frame variance of gain-compensated samples: a frame recorded ``g`` times the
    reference's signal, divided by ``g``, has variance ``variance(g x) / g^2``."""

    def __init__(self, model: NoiseModel, gains: np.ndarray):
        self.model = model
        self.gains = np.asarray(gains, np.float32).reshape(-1, 1, 1, 3)

    def __call__(self, mu: np.ndarray) -> np.ndarray:
        """(N, h, w, 3) variances of each frame's sample at the value ``mu`` (h, w, 3).

        Where every gain is 1 (exposure locked, or no gain applied) every frame's variance is
        the same: computed once and broadcast (read-only), N times less work, same values
        (``1 * mu`` and ``/ 1`` are exact)."""
        if np.all(self.gains == 1.0):
            return np.broadcast_to(
                self.model.variance(mu[None]), (self.gains.shape[0],) + np.shape(mu)
            )
        return self.model.variance(self.gains * mu[None]) / (self.gains * self.gains)


def middle_rows(height: int, rows: int) -> tuple[int, int]:
    """``(r0, r1)``: the ``rows`` rows in the middle of an image ``height`` rows high (all of
    them when it has fewer), where the noise measurements read the stack."""
    r0 = max(0, height // 2 - rows // 2)
    return r0, min(height, r0 + rows)


def capture_noise(
    capture: Capture,
    sample_band: Callable[[int, int], tuple],
    tone: ToneCurve,
    choice: str,
    scale: float,
    rows: int,
    warn: Callable[[str], None],
    chunk_rows: int | None = None,
    per_channel: bool = False,
) -> NoiseModel:
    """The noise model a run uses, following ``noise: choice`` (auto, sensor or data).

    Parameters
    ----------
    sample_band
        ``(r0, r1) -> (stack, valid, resolution)`` of reference rows [r0, r1)
        (:meth:`~difftex.plugins.composite.bands.BandLoader.band`); the data estimate is taken
        from the ``rows`` middle rows, read ``chunk_rows`` at a time (None: all at once; the
        estimate is the same, :func:`column_spread` being per pixel).
    scale
        ``noise_scale``: every sd is multiplied by it (:meth:`NoiseModel.scaled`).
    warn
        Called once when the frames are too few to estimate the noise and the capture gives
        none: 1 level of 8 bits is assumed.
    per_channel
        ``noise_channels: each``: the data estimate gives each channel its own scale
        (:func:`channel_scale`).

    Raises
    ------
    StageError
        ``noise: sensor`` on a capture without a ``metadata.sensor`` block.
    """
    from_sensor = sensor_noise(capture.metadata, capture.bit_depth, tone)
    sensor = (capture.metadata or {}).get("sensor") or {}
    jpeg = sensor.get("jpeg_quality") is not None or any(
        f.path.suffix.lower() in (".jpg", ".jpeg") for f in capture.frames[:1]
    )
    want_data = choice == "data" or from_sensor is None or (choice == "auto" and jpeg)
    if choice == "sensor" and from_sensor is None:
        raise StageError(
            "noise: sensor but capture.yaml has no metadata.sensor block",
            path=capture.yaml_path,
            fix="use noise: auto or data",
        )
    model = from_sensor
    if want_data and choice != "sensor":
        r0, r1 = middle_rows(capture.height, rows)
        step = max(1, r1 - r0 if chunk_rows is None else int(chunk_rows))
        meds, mads = [], []
        for a in range(r0, r1, step):
            stack, valid, _ = sample_band(a, min(r1, a + step))
            med, mad = column_spread(stack, valid)
            meds.append(med)
            mads.append(mad)
            del stack, valid
        measured = fit_noise(
            np.concatenate(meds),
            np.concatenate(mads),
            tone,
            capture.bit_depth,
            per_channel=per_channel,
        )
        if measured is None and from_sensor is None:
            warn("too few frames to estimate the noise; assuming 1 level of 8 bits")
            measured = NoiseModel(0.0, 0.0, (1 / 255) ** 2, tone, "assumed")
        if measured is not None:
            model = (
                NoiseModel(
                    measured.read_noise,
                    measured.shot_noise,
                    measured.quant,
                    tone,
                    "sensor+data",
                    floor=from_sensor,
                    channel_scale=measured.channel_scale,
                )
                if from_sensor is not None and choice == "auto"
                else measured
            )
    return model.scaled(scale) if scale != 1.0 else model


__all__ = [
    "NoiseModel",
    "FrameNoise",
    "quantisation_variance",
    "sensor_noise",
    "estimate_noise",
    "column_spread",
    "fit_noise",
    "channel_scale",
    "nanmedian_of_columns",
    "capture_noise",
    "middle_rows",
    "MAD_TO_SIGMA",
]
