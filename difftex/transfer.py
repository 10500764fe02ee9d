"""The frames' transfer function (how stored values relate to light), for outputs that must be
linear light (texture.exr) whatever the frames were.

What a capture says (docs/DESIGN.md section 1): ``metadata.sensor.tone_curve`` when it names
``srgb`` or ``linear``; otherwise 8/16-bit frames are sRGB (phone PNG/JPEG/TIFF) and float
frames (EXR) linear. The same rule as the compositors' ``tone_curve: auto``.
"""

from __future__ import annotations

import numpy as np

TRANSFERS = ("srgb", "linear")


def capture_transfer(metadata: dict | None, bit_depth: int) -> str:
    """``"srgb"`` or ``"linear"``: the sensor block's ``tone_curve`` when it names one, else
    linear for float frames (``bit_depth`` 32) and sRGB for 8/16-bit ones."""
    sensor = (metadata or {}).get("sensor") or {}
    named = str(sensor.get("tone_curve", "") if isinstance(sensor, dict) else "").lower()
    if named in TRANSFERS:
        return named
    return "linear" if bit_depth == 32 else "srgb"


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1] (float32 out, clipped to [0, 1])."""
    e = np.clip(np.asarray(encoded, dtype=np.float32), 0.0, 1.0)
    return np.where(
        e <= 0.04045,
        e * np.float32(1 / 12.92),
        ((e + np.float32(0.055)) * np.float32(1 / 1.055)) ** np.float32(2.4),
    ).astype(np.float32)


def to_linear(encoded: np.ndarray, transfer: str) -> np.ndarray:
    """Stored values (float, [0, 1] scale) in linear light under ``transfer``."""
    if transfer == "linear":
        return np.asarray(encoded, dtype=np.float32)
    if transfer == "srgb":
        return srgb_to_linear(encoded)
    raise ValueError(f"unknown transfer function {transfer!r} (one of {TRANSFERS})")
