"""The phone camera's sensor: locked exposure, vignetting, noise, clipping, tone curve, encoding.

Linear radiance L becomes the sensor signal ``x = exposure * vignette * L`` (1.0 = white, the
clipping level). Noise is Gaussian with the Poisson-plus-read variance of a real sensor,
``var = shot_noise * x + read_noise**2``; then x is clipped to [0, 1], passed through the sRGB
tone curve and quantised to 8 or 16 bits (optionally JPEG-compressed). The exposure is chosen
once, at the reference frame, then locked, as the paper's capture app does: metering on the
sample (its median luminance to ``exposure_target``) but never so bright that the sample's
diffuse part exceeds ``diffuse_headroom`` (a careful capture keeps the diffuse colour unclipped;
highlights clip freely). The same model without noise produces the diffuse truth, so the truth
is what a noiseless camera with the same exposure records.

Phones drift even with the exposure locked (the ISO step, white balance, auto-exposure creep),
so a frame may carry a per-channel ``gain`` on top of the locked exposure
(:func:`exposure_gains`: log-normal, ``exposure_jitter`` common to the channels plus
``white_balance_jitter`` per channel; the reference frame's gain is 1, so the truth is
unchanged). The gain scales the signal before the noise, as a longer exposure would.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .colour import linear_to_srgb, luminance
from .scene import CameraSpec


@dataclass
class Sensor:
    exposure: float
    read_noise: float
    shot_noise: float
    bit_depth: int = 8
    jpeg_quality: int | None = None
    vignetting: float = 0.0
    exposure_jitter: float = 0.0
    white_balance_jitter: float = 0.0

    @classmethod
    def locked(
        cls,
        spec: CameraSpec,
        reference_linear: np.ndarray,
        reference_diffuse: np.ndarray,
        material: np.ndarray,
    ) -> Sensor:
        """Exposure fixed from the reference frame (or the scene's value); ``material`` is the
        boolean mask of sample pixels in the reference."""
        exposure = spec.exposure
        if exposure is None:
            region = material if material.any() else np.ones(material.shape, bool)
            median = float(np.median(luminance(reference_linear[region])))
            brightest = float(np.percentile(reference_diffuse[region].max(axis=-1), 99.9))
            exposure = min(
                spec.exposure_target / max(median, 1e-12),
                spec.diffuse_headroom / max(brightest, 1e-12),
            )
        return cls(
            float(exposure),
            spec.read_noise,
            spec.shot_noise,
            spec.bit_depth,
            spec.jpeg_quality,
            spec.vignetting,
            spec.exposure_jitter,
            spec.white_balance_jitter,
        )

    @property
    def dtype(self):
        return np.uint8 if self.bit_depth == 8 else np.uint16

    @property
    def suffix(self) -> str:
        return ".jpg" if self.jpeg_quality is not None else ".png"

    def vignette(self, height: int, width: int) -> np.ndarray:
        """Gain map 1 - v * (r / r_corner)^2 about the image centre."""
        if self.vignetting == 0:
            return np.ones((height, width), np.float32)
        y, x = np.mgrid[0:height, 0:width].astype(np.float64)
        r2 = (x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2
        return (1 - self.vignetting * r2 / r2.max()).astype(np.float32)

    def signal(self, linear: np.ndarray, gain=None) -> np.ndarray:
        """Exposed linear signal (1 = clipping); ``gain`` (RGB) is a frame's exposure jitter."""
        x = linear * self.exposure * self.vignette(*linear.shape[:2])[..., None]
        if gain is not None:
            x = x * np.asarray(gain, np.float32)
        return x

    def record(self, linear: np.ndarray, rng: np.random.Generator | None, gain=None) -> np.ndarray:
        """Linear radiance (RGB) -> stored pixel values (RGB, uint8/uint16), noisy if ``rng``."""
        x = self.signal(linear, gain).astype(np.float64)
        if rng is not None and (self.read_noise > 0 or self.shot_noise > 0):
            sigma = np.sqrt(self.shot_noise * np.clip(x, 0, None) + self.read_noise**2)
            x = x + sigma * rng.standard_normal(x.shape)
        return self.quantise(linear_to_srgb(np.clip(x, 0.0, 1.0)))

    def quantise(self, encoded: np.ndarray) -> np.ndarray:
        top = 255.0 if self.bit_depth == 8 else 65535.0
        return np.clip(np.rint(encoded * top), 0, top).astype(self.dtype)

    def encode(self, rgb: np.ndarray, lossy: bool = True) -> bytes:
        """PNG (or JPEG when ``jpeg_quality`` and ``lossy``) bytes of an RGB image."""
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        if lossy and self.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise RuntimeError("OpenCV could not encode a frame")
        return buf.tobytes()

    def metadata(self) -> dict:
        """The noise model, for noise-aware consumers (capture.yaml ``metadata.sensor``)."""
        return {
            "model": "x = exposure * frame_gain * vignette * radiance; x += N(0, shot_noise * x"
            " + read_noise^2); clip to [0, 1]; tone curve; quantise",
            "exposure": self.exposure,
            "read_noise": self.read_noise,
            "shot_noise": self.shot_noise,
            "gain": self.shot_noise,
            "white_level": 1.0,
            "black_level": 0.0,
            "bit_depth": self.bit_depth,
            "tone_curve": "srgb",
            "jpeg_quality": self.jpeg_quality,
            "vignetting": self.vignetting,
            "exposure_jitter": self.exposure_jitter,
            "white_balance_jitter": self.white_balance_jitter,
            "noise_domain": "linear signal before the tone curve, 1.0 = clipping",
        }


def exposure_gains(
    frames: int, exposure_jitter: float, white_balance_jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """(frames, 3) RGB gains: frame 0 (the reference, where the exposure was locked) 1, every
    other ``exp(exposure_jitter * z + white_balance_jitter * z_c)`` with ``z`` one standard
    normal per frame (exposure: all channels) and ``z_c`` one per channel (white balance).
    Drawn whatever the jitter, so a jitter of 0 gives exactly 1 and leaves the other random
    streams alone."""
    z = rng.standard_normal((frames, 4))
    gains = np.exp(exposure_jitter * z[:, :1] + white_balance_jitter * z[:, 1:])
    gains[0] = 1.0
    return gains
