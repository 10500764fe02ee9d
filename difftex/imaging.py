"""Small image helpers shared by the stage plugins: grey, the saturation level, high-pass, and
the work-size rounding of the OpenCL helpers.

Plain numpy/OpenCV, so every stage reads a grey image, a clipped highlight and a high-passed
texture the same way. The framework never imports this module at start-up (``difftex
--version`` stays fast); stages import it when they load.
"""

from __future__ import annotations

import cv2
import numpy as np

#: grey values (float, [0, 1]) at or above this are clipped highlights: masked out of ECC, the
#: flow polish and the phase correlation, which would otherwise align highlights, not texture
SATURATED = 0.98


def as_grey(image: np.ndarray) -> np.ndarray:
    """float32 grey of a BGR image; a 2-D image is taken as grey already.

    The matcher converts each frame once for its features and its flow polish; the scorer, the
    ECC refinement and the fitter's edge search use the same conversion.
    """
    image = np.asarray(image, dtype=np.float32)
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


#: rows of a stored frame converted to float at a time by :func:`grey_of_stored`: a band of a
#: 5 MP frame (2 MB as float BGR) stays in cache, where the whole float frame (60 MB) would be
#: written to fresh pages and read back
GREY_BAND_ROWS = 64


def grey_of_stored(image: np.ndarray) -> np.ndarray:
    """float32 grey in [0, 1] of a frame as stored (uint8 or uint16 BGR, or float), equal bit
    for bit to ``as_grey(to_float(image))`` without the float colour frame: converted in bands
    of :data:`GREY_BAND_ROWS` rows, which at 5 MP is 15x faster (4 against 55 ms)."""
    image = np.asarray(image)
    if image.ndim == 2 or image.dtype not in (np.uint8, np.uint16):
        from .imageio import to_float

        return as_grey(to_float(image))
    scale = np.float32(1 / 255) if image.dtype == np.uint8 else np.float32(1 / 65535)
    height, width = image.shape[:2]
    grey = np.empty((height, width), np.float32)
    band = np.empty((min(GREY_BAND_ROWS, height), width, image.shape[2]), np.float32)
    for r0 in range(0, height, GREY_BAND_ROWS):
        r1 = min(height, r0 + GREY_BAND_ROWS)
        part = band[: r1 - r0]
        part[...] = image[r0:r1]  # as to_float: the stored value, then scaled in place
        part *= scale
        cv2.cvtColor(part, cv2.COLOR_BGR2GRAY, dst=grey[r0:r1])
    return grey


def high_pass(grey_image: np.ndarray, sigma: float) -> np.ndarray:
    """``grey - Gaussian(sigma)`` as float32: removes shading and broad glare, keeps the texture
    that ECC, optical flow and phase correlation lock onto."""
    return (grey_image - cv2.GaussianBlur(grey_image, (0, 0), sigma)).astype(np.float32)


def in_every_channel(within: np.ndarray, where: np.ndarray) -> np.ndarray:
    """``where & within.all(axis=-1)`` for a (..., C) bool ``within`` and a (...) ``where``:
    a pixel's test passed in every channel. One ``&`` per channel: numpy's ``all`` over a
    3-long last axis is a slow reduction (2.5 s at 5 MP for a 30-frame stack)."""
    out = np.array(where, dtype=bool, copy=True)
    for c in range(within.shape[-1]):
        out &= within[..., c]
    return out


def round_up(n: int, step: int) -> int:
    """The smallest multiple of ``step`` that is at least ``n`` (an OpenCL global work size must
    be a multiple of the work-group size)."""
    return (n + step - 1) // step * step
