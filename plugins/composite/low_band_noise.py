"""How much more noise one colour channel's low bands keep than another's, measured on the
capture (``compositor.robust_min``'s glare scale, :func:`~.emg.band_glare`).

The glare scale takes off the spread that noise alone gives a frame's low band, predicted
from the per-sample noise for white noise (:func:`~.envelope.lowpass_noise_factor`). JPEG
codes chroma on a 2x2 grid and in 8x8 blocks, so its chroma noise is correlated over several
pixels and a low band keeps more of it, most in blue (Y + 1.77 Cb). The leftover reads as
glare, and blue's envelope leans further than green's: on the glazed tiles' train seed blue
ends -1.5 levels low, green -0.2. Measured there, the 2 px band keeps 3.3x the white-noise
share in blue, 2.4x in green and 3.0x in red (PNG renders: 1.5x in every channel).

Only the channels' ratio is used (:func:`channel_low_band_scale`: 1 for the least
inflated): the common part, also present in PNG renders, is what ``glare_multiplier`` was
tuned with.
"""

from __future__ import annotations

import math

import numpy as np

from .envelope import masked_lowpass
from .noise_model import column_spread

#: rows read for the measurement (the middle of the reference), whatever the band size
LOW_BAND_ROWS = 64
#: the fine and wide bands: the glare scale's own (``glare_fine_sigma_px``, ``glare_sigma_px``)
FINE_SIGMA, WIDE_SIGMA = 2.0, 8.0


def channel_low_band_scale(
    stack: np.ndarray,
    valid: np.ndarray,
    fine: float = FINE_SIGMA,
    wide: float = WIDE_SIGMA,
    min_frames: int = 4,
    min_pixels: int = 1000,
) -> tuple[float, ...] | None:
    """Per channel, the noise a ``fine`` low band keeps, relative to the channel keeping the
    least (>= 1 each), or None with too little data.

    ``stack`` (N, rows, W, C) linear, ``valid`` (N, rows, W). Per pixel, the spread across the
    frames (MAD, :func:`~.noise_model.column_spread`) of ``fine - wide`` band (each frame's
    smooth glare, the part a wide band holds, taken off) against that of ``sample - wide``
    band; the ratio of their medians over the pixels is the fine band's noise share. The
    texture is the same in every frame and drops out of a spread across frames; a highlight in
    a minority of them does not move a median.
    """
    n, rows, width, channels = stack.shape
    margin = int(math.ceil(3 * wide))
    if channels < 2 or n < min_frames or rows <= 2 * margin:
        return None
    inner = slice(margin, rows - margin)
    raw = np.empty((n, rows - 2 * margin, width, channels), np.float32)
    band = np.empty_like(raw)
    ok = np.empty((n, rows - 2 * margin, width), bool)
    for i in range(n):
        low_fine, _ = masked_lowpass(stack[i], valid[i], fine)
        low_wide, inside = masked_lowpass(stack[i], valid[i], wide)
        raw[i] = (stack[i] - low_wide)[inner]
        band[i] = (low_fine - low_wide)[inner]
        ok[i] = (valid[i] & inside)[inner]
    _, spread_raw = column_spread(raw, ok, min_frames)
    _, spread_band = column_spread(band, ok, min_frames)
    if spread_raw.shape[0] < min_pixels:
        return None
    raw_sd = np.median(spread_raw, axis=0)
    band_sd = np.median(spread_band, axis=0)
    if np.any(raw_sd <= 0):
        return None
    share = band_sd / raw_sd
    return tuple(float(s) for s in share / share.min())


__all__ = ["channel_low_band_scale", "LOW_BAND_ROWS"]
