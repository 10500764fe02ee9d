"""The noise part of the split lean's offset (``method: emg``, ``lean_noise: all``).

The leaning envelope (:func:`~.emg.emg_composite`, ``glare_multiplier``) takes off part of the
glare every frame carries, and also picks each pixel's luckiest noise draw. :func:`~.emg.
split_lean` drops the pick's fine grain but keeps its mean: an offset of about one noise sd
below the data, larger in the noisier channel. On the JPEG glazed tiles' train seed it leaves
the diffuse image -0.9 levels low, and blue (JPEG's coarsest channel) -1.5.

That mean is measured here on the capture itself: the same envelope (same noise sd, glare
scale and weights) is solved on the frames' 2 px low bands, which keep the glare and little
noise, once as they are and once with fresh Gaussian noise of the model's sd added. The
difference is what the noise alone does to the lean; :func:`~.emg.split_lean` subtracts it
before taking the offset's low band. The envelope is per pixel, so it is solved on a grid of
every ``stride``-th pixel (the offset is smoothed over ``lean_sigma_px`` anyway) and held
constant over each grid cell. The noise of a grid point is a hash of its position in the
reference image, the frame and the stage's seed, so a band of rows sees the same draws as the
whole image (:func:`hashed_normal`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .envelope import lowest_sample

_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser: a well-mixed 64-bit value per input (uint64, wrapping)."""
    with np.errstate(over="ignore"):
        x = x + _GOLDEN
        x = (x ^ (x >> np.uint64(30))) * _MIX1
        x = (x ^ (x >> np.uint64(27))) * _MIX2
        return x ^ (x >> np.uint64(31))


def hashed_normal(seed: int, rows: np.ndarray, cols: np.ndarray, frames: int, channels: int):
    """Standard normal draws (frames, len(rows), len(cols), channels) float32, each a function
    of (seed, row, column, frame, channel) only: a band of rows draws what the whole image
    draws there (Box-Muller on two 32-bit halves of one SplitMix64 hash)."""
    r = np.asarray(rows, np.uint64)[None, :, None, None]
    c = np.asarray(cols, np.uint64)[None, None, :, None]
    f = np.arange(frames, dtype=np.uint64)[:, None, None, None]
    ch = np.arange(channels, dtype=np.uint64)[None, None, None, :]
    with np.errstate(over="ignore"):
        key = (((r * np.uint64(1 << 20) + c) * np.uint64(1 << 12) + f) << np.uint64(2)) + ch
        h = _splitmix(key ^ _splitmix(np.uint64(seed & 0xFFFFFFFF)))
    u1 = ((h >> np.uint64(40)).astype(np.float64) + 0.5) / float(1 << 24)
    u2 = ((h & np.uint64(0xFFFFFF)).astype(np.float64) + 0.5) / float(1 << 24)
    z = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return z.astype(np.float32)


def grid_start(origin: int, stride: int) -> int:
    """The first index >= 0 of a band starting at ``origin`` whose global index is a multiple
    of ``stride``."""
    return (-origin) % stride


def lean_noise_bias(
    lows: np.ndarray,
    low_valid: np.ndarray,
    sigma: np.ndarray,
    glare: np.ndarray,
    weights: np.ndarray,
    envelope: Callable,
    *,
    origin: tuple[int, int],
    stride: int,
    seed: int,
    outlier_sigma: float,
) -> np.ndarray:
    """Per pixel (h, w, C) float32: the mean shift Gaussian noise of sd ``sigma`` gives the
    envelope ``envelope`` with glare scale ``glare`` and ``weights``, solved on the frames'
    low bands ``lows`` (N, h, w, C) at every ``stride``-th row and column (global, from
    ``origin`` = the band's (row, column) in the reference) and held over each grid cell.

    ``sigma`` (N, h, w, C) may be a broadcast view; ``glare`` (h, w, C); ``weights`` (N, h, w).
    0 where fewer than two frames have a low band."""
    n, h, w, channels = lows.shape
    r0, c0 = grid_start(origin[0], stride), grid_start(origin[1], stride)
    # a cell's value comes from the grid point at or above-left of it; the band's first rows
    # and columns before the first grid point take the next one
    ys, xs = np.arange(r0, h, stride), np.arange(c0, w, stride)
    if ys.size == 0 or xs.size == 0:
        return np.zeros((h, w, channels), np.float32)
    grid = np.ix_(ys, xs)
    low = lows[:, grid[0], grid[1]]
    ok = low_valid[:, grid[0], grid[1]]
    sd = np.ascontiguousarray(sigma[:, grid[0], grid[1]], np.float32)
    g = np.ascontiguousarray(glare[grid[0], grid[1]], np.float32)
    wt = np.ascontiguousarray(weights[:, grid[0], grid[1]], np.float32)
    z = hashed_normal(seed, ys + origin[0], xs + origin[1], n, channels)
    noisy = np.ascontiguousarray(low + sd * z, np.float32)
    low = np.ascontiguousarray(low, np.float32)

    clean = envelope(low, ok, sd, g, lowest_sample(low, ok), wt, outlier_sigma=outlier_sigma)
    shaken = envelope(noisy, ok, sd, g, lowest_sample(noisy, ok), wt, outlier_sigma=outlier_sigma)
    bias = np.where((ok.sum(axis=0) >= 2)[..., None], shaken - clean, 0.0).astype(np.float32)
    # back to every pixel: nearest grid point at or before it (the first point for the rows
    # and columns before the first one)
    row_of = np.clip((np.arange(h) - r0) // stride, 0, ys.size - 1)
    col_of = np.clip((np.arange(w) - c0) // stride, 0, xs.size - 1)
    return bias[row_of][:, col_of]


__all__ = ["hashed_normal", "grid_start", "lean_noise_bias"]
