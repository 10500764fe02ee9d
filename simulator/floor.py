"""The specular floor: per reference pixel, the least specular light any frame recorded there.

It is what no per-pixel lower envelope of the frames can take off (docs/best.md, "The specular
floor, measured"), written to the ground truth as ``diffuse_floor_reference`` (and
``diffuse_floor_texture``) so that benchmarks can tell the error a method leaves from the error
the capture leaves (``floor_mse``, ``texture_floor_mse``, ``diffuse_mse_floor``).
"""

from __future__ import annotations

import cv2
import numpy as np


class SpecularFloor:
    """Per reference pixel, the least specular radiance any frame recorded there.

    For a flat sample under distant light the specular radiance a camera sees at a point is a
    function of the viewing direction alone, so ``diffuse + c`` and ``specular - c`` explain
    every frame equally well for any constant ``c`` up to the least specular of any direction
    the frames saw (the floor's minimum: beyond every method); and a per-pixel lower envelope,
    which cannot see below what every frame carries at that pixel, reaches at best
    ``diffuse + floor``. The floor comes from the noise-free specular passes warped to
    the reference by the true plane homographies (bilinear; a pixel counts for a frame only
    where the whole interpolation footprint lies inside it). Each pass is first smoothed
    (Gaussian ``denoise_px``): its Monte Carlo noise would otherwise pull the minimum over 30
    frames down by about two sd (on low_albedo at 16 spp, 0.0025 linear or 2 levels, a fifth of
    the floor). What smoothing leaves of that noise still biases it low: the floor is a lower
    bound.
    """

    def __init__(self, height: int, width: int, denoise_px: float = 2.0):
        self.size = (width, height)
        self.denoise_px = float(denoise_px)
        self.value = np.full((height, width, 3), np.inf, np.float32)

    def add(self, specular: np.ndarray, homography: np.ndarray) -> None:
        """Fold in one frame's specular pass (linear radiance, frame pixels)."""
        flags = cv2.INTER_LINEAR
        specular = specular.astype(np.float32)
        if self.denoise_px > 0:
            specular = cv2.GaussianBlur(
                specular, (0, 0), self.denoise_px, borderType=cv2.BORDER_REPLICATE
            )
        warped = cv2.warpPerspective(
            specular,
            homography,
            self.size,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        inside = (
            cv2.warpPerspective(
                np.ones(specular.shape[:2], np.float32),
                homography,
                self.size,
                flags=flags,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            >= 0.999
        )
        np.minimum(self.value, np.where(inside[..., None], warped, np.inf), out=self.value)

    def result(self) -> np.ndarray:
        """(H, W, 3) float32 linear radiance; 0 where no frame saw the pixel."""
        return np.where(np.isfinite(self.value), self.value, 0.0).astype(np.float32)
