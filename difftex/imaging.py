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


def high_pass(grey_image: np.ndarray, sigma: float) -> np.ndarray:
    """``grey - Gaussian(sigma)`` as float32: removes shading and broad glare, keeps the texture
    that ECC, optical flow and phase correlation lock onto."""
    return (grey_image - cv2.GaussianBlur(grey_image, (0, 0), sigma)).astype(np.float32)


def round_up(n: int, step: int) -> int:
    """The smallest multiple of ``step`` that is at least ``n`` (an OpenCL global work size must
    be a multiple of the work-group size)."""
    return (n + step - 1) // step * step
