"""Radiometry helpers for compositing in linear radiance: the tone curve, vignetting, and
per-frame exposure gains.

Why linear: a highlight *adds* radiance, and noise is a property of the linear sensor signal,
so the tests "is this sample consistent with the lowest one within the noise" and "how much
brighter is this frame" are only simple in linear units. Frames store encoded values (sRGB for
8/16-bit PNG and JPEG), so every frame is decoded with :func:`to_linear` first and the result
encoded back with :func:`from_linear`.

Why gains: a phone's exposure lock is not perfect (auto-exposure creeps, the ISO step changes),
and a per-pixel minimum lets the darkest frame win *everywhere*: a frame 10 % under-exposed takes
10 % off the whole texture. :func:`estimate_gain` measures each frame's per-channel gain relative
to the reference, robustly, on pixels where neither frame shows a highlight: it is the mode of
the per-pixel log ratio (a trimmed median iterated towards the main cluster), computed on
low-passed images (noise and small misalignments average out) between a dark floor (noise
dominates the ratio) and a bright ceiling (clipping).

Why vignetting: the same surface point lies near the image centre in one frame and near a
corner in another, so with lens fall-off its recorded radiance differs from frame to frame by up
to the vignetting strength; a minimum then picks the frame that saw it in a corner. When the
capture's sensor block (``metadata.sensor.vignetting``, the simulator's model ``1 - v r^2 /
r_corner^2``) gives the fall-off, :func:`vignette_at` undoes it per frame and re-applies the
reference's, so the composite matches what the reference camera records.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from difftex.geometry import resize_transform, warp_to_reference
from difftex.imageio import to_float

#: linear values below this are too dark for a gain ratio (noise dominates); above the ceiling
#: they may be clipped
GAIN_DARK_FLOOR = 0.01
GAIN_BRIGHT_CEILING = 0.9


# --------------------------------------------------------------------------- tone curve


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1] (float32 out)."""
    e = np.clip(np.asarray(encoded, dtype=np.float32), 0.0, 1.0)
    return np.where(
        e <= 0.04045,
        e * np.float32(1 / 12.92),
        ((e + np.float32(0.055)) * np.float32(1 / 1.055)) ** np.float32(2.4),
    ).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """sRGB encoding of linear values (clipped to [0, 1], float32 out)."""
    x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    return np.where(
        x <= 0.0031308,
        x * np.float32(12.92),
        np.float32(1.055) * x ** np.float32(1 / 2.4) - np.float32(0.055),
    ).astype(np.float32)


def srgb_slope(linear: np.ndarray) -> np.ndarray:
    """d(linear)/d(encoded) at ``linear``: how an encoded step (quantisation) maps to linear."""
    # with e = 1.055 x^(1/2.4) - 0.055: 2.4 / 1.055 ((e + 0.055) / 1.055)^1.4 = 2.4 / 1.055
    # x^(7/12), one power instead of two (the noise model calls this on every stacked sample)
    x = np.clip(np.asarray(linear, dtype=np.float32), np.float32(1e-7), np.float32(1.0))
    return np.where(
        x <= 0.0031308, np.float32(1 / 12.92), np.float32(2.4 / 1.055) * x ** np.float32(7 / 12)
    ).astype(np.float32)


@dataclass(frozen=True)
class ToneCurve:
    """The frames' encoding: ``srgb`` (8/16-bit phone images) or ``linear`` (float EXR)."""

    name: str = "srgb"

    def to_linear(self, encoded: np.ndarray) -> np.ndarray:
        if self.name == "linear":
            return np.asarray(encoded, dtype=np.float32)
        return srgb_to_linear(encoded)

    def decode(self, stored: np.ndarray) -> np.ndarray:
        """Linear float32 pixels of a frame as stored (:meth:`to_linear` of
        :func:`difftex.imageio.to_float`, the same values): 8- and 16-bit frames through a
        table of every stored value, one lookup per sample instead of a power."""
        if stored.dtype == np.uint8 or stored.dtype == np.uint16:
            table = _decode_table(self.name, stored.dtype.itemsize)
            if stored.dtype == np.uint8:
                return cv2.LUT(stored, table)
            return table[stored]
        return self.to_linear(to_float(stored))

    def from_linear(self, linear: np.ndarray) -> np.ndarray:
        if self.name == "linear":
            return np.asarray(linear, dtype=np.float32)
        return linear_to_srgb(linear)

    def slope(self, linear: np.ndarray) -> np.ndarray:
        if self.name == "linear":
            return np.ones_like(np.asarray(linear, dtype=np.float32))
        return srgb_slope(linear)


@functools.lru_cache(maxsize=4)
def _decode_table(name: str, itemsize: int) -> np.ndarray:
    """:meth:`ToneCurve.to_linear` of every 8-bit (``itemsize`` 1) or 16-bit stored value,
    float32, as :func:`difftex.imageio.to_float` scales it."""
    dtype = np.uint8 if itemsize == 1 else np.uint16
    table = ToneCurve(name).to_linear(to_float(np.arange(np.iinfo(dtype).max + 1, dtype=dtype)))
    table.setflags(write=False)
    return table


def tone_curve_for(metadata: dict | None, bit_depth: int, choice: str = "auto") -> ToneCurve:
    """``choice`` srgb/linear, or ``auto``: the sensor block's ``tone_curve`` when it names one,
    else linear for float frames (EXR) and sRGB for 8/16-bit ones."""
    if choice in ("srgb", "linear"):
        return ToneCurve(choice)
    sensor = (metadata or {}).get("sensor") or {}
    named = str(sensor.get("tone_curve", "")).lower()
    if named in ("srgb", "linear"):
        return ToneCurve(named)
    return ToneCurve("linear" if bit_depth == 32 else "srgb")


# --------------------------------------------------------------------------- vignetting


def vignette_at(
    points_x: np.ndarray, points_y: np.ndarray, width: int, height: int, strength: float
) -> np.ndarray:
    """The simulator's vignetting gain ``1 - v r^2 / r_corner^2`` (about the image centre) at
    frame pixel coordinates (any shape); 1 everywhere when ``strength`` is 0."""
    if strength == 0:
        return np.ones(np.shape(points_x), np.float32)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    r2_corner = cx * cx + cy * cy
    r2 = (np.asarray(points_x, np.float64) - cx) ** 2 + (np.asarray(points_y, np.float64) - cy) ** 2
    return (1.0 - strength * r2 / r2_corner).astype(np.float32)


# --------------------------------------------------------------------------- gains


@dataclass
class GainEstimate:
    """Per-channel gain (BGR) of a frame relative to the reference, and how it was found."""

    gain: np.ndarray  # (3,) float64; frame_linear ~ gain * reference_linear
    pixels: list[int] = field(default_factory=list)  # inlier pixels per channel
    spread: list[float] = field(default_factory=list)  # robust sd of the ratio per channel
    method: str = "ratio"

    def info(self) -> dict:
        return {
            "gain_bgr": [round(float(g), 5) for g in self.gain],
            "pixels": self.pixels,
            "ratio_sd": [round(float(s), 5) for s in self.spread],
            "method": self.method,
        }


def _masked_blur(
    image: np.ndarray, valid: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian blur of ``image`` over ``valid`` pixels only; valid eroded by the kernel."""
    if sigma <= 0:
        return image, valid
    radius = int(np.ceil(3 * sigma))
    blurred = cv2.GaussianBlur(
        np.where(valid[..., None], image, 0).astype(np.float32), (0, 0), sigma
    )
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    out = blurred / np.maximum(weight, 1e-6)[..., None]
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    # only data borders erode: at the image edge the normalised blur is a fair average
    inner = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)
    return out.astype(np.float32), inner


def estimate_gain(
    frame: np.ndarray,
    reference: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    blur_sigma: float = 1.5,
    dark_floor: float = GAIN_DARK_FLOOR,
    bright_ceiling: float = GAIN_BRIGHT_CEILING,
    iterations: int = 5,
    min_pixels: int = 200,
) -> GainEstimate:
    """Reference function: per-channel gain of ``frame`` relative to ``reference``.

    Both are *linear*, aligned (the frame warped onto the reference), H x W x 3; ``valid`` marks
    the pixels the warped frame covers. The log ratio ``log(frame / reference)`` of the
    low-passed images is taken over pixels where both lie in ``[dark_floor, bright_ceiling]``;
    its median is then iterated towards the main cluster by keeping only ratios within
    ``max(3 robust sd, 0.01)`` of the current value: a highlight in the frame (ratio far above)
    or in the reference (far below) never belongs to it. A channel with fewer than
    ``min_pixels`` usable pixels keeps gain 1.
    """
    frame = np.asarray(frame, np.float32)
    reference = np.asarray(reference, np.float32)
    valid = np.ones(frame.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    f, inner = _masked_blur(frame, valid, blur_sigma)
    r, _ = _masked_blur(reference, np.ones_like(valid), blur_sigma)
    gains, pixels, spreads = np.ones(3), [], []
    for c in range(3):
        a, b = f[..., c], r[..., c]
        use = (
            inner
            & (a >= dark_floor)
            & (a <= bright_ceiling)
            & (b >= dark_floor)
            & (b <= bright_ceiling)
        )
        ratio = np.log(a[use]) - np.log(b[use])
        if ratio.size < min_pixels:
            pixels.append(int(ratio.size))
            spreads.append(float("nan"))
            continue
        g = float(np.median(ratio))
        kept = ratio
        for _ in range(iterations):
            sd = 1.4826 * float(np.median(np.abs(kept - g)))
            window = max(3.0 * sd, 0.01)
            kept = ratio[np.abs(ratio - g) <= window]
            if kept.size < min_pixels:
                break
            g = float(np.median(kept))
        gains[c] = float(np.exp(g))
        pixels.append(int(kept.size))
        spreads.append(1.4826 * float(np.median(np.abs(kept - g))) if kept.size else float("nan"))
    return GainEstimate(gains, pixels, spreads)


def band_pass(
    image: np.ndarray, valid: np.ndarray, inner_sigma: float, outer_sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Difference of two Gaussians over ``valid`` pixels (normalised convolutions), and the
    pixels where both are fully supported."""
    a, va = _masked_blur(image, valid, inner_sigma)
    b, vb = _masked_blur(image, valid, outer_sigma)
    return a - b, va & vb


def estimate_contrast_gain(
    frame: np.ndarray,
    reference: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    inner_sigma: float = 3.0,
    outer_sigma: float = 12.0,
    tile: int = 24,
    bright_ceiling: float = GAIN_BRIGHT_CEILING,
    top_fraction: float = 0.5,
    iterations: int = 5,
    min_tiles: int = 8,
) -> GainEstimate | None:
    """Reference function: per-channel gain from the ratio of *texture contrast*.

    A glossy coat adds a smooth glare to every frame, different in each: the plain ratio of
    two frames then measures glare, not exposure (on a glazed tile under softboxes, a frame
    with 3 % less glare than the reference reads as 3 % under-exposed, and "correcting" it
    puts the glare back). Glare adds; exposure multiplies. A band-pass (difference of
    Gaussians ``inner_sigma`` - ``outer_sigma`` px, in linear units) removes what is smooth and
    keeps the texture, which an exposure change scales and glare does not.

    The band-pass is compared tile by tile (``tile`` px, fully covered, nothing clipped), as
    the ratio of the tiles' *summed absolute* band-pass: the peak response to an edge falls
    with the blur of a distant or oblique frame, its integral across the edge hardly at all
    (blur widens the response as it lowers it). The gain is the trimmed median (iterated
    towards the main cluster, as :func:`estimate_gain` does) of that ratio over the
    ``top_fraction`` most contrasted tiles of the reference; a highlight spoils a few tiles,
    not the median. None when fewer than ``min_tiles`` tiles qualify (a featureless sample):
    use the plain ratio then.
    """
    frame = np.asarray(frame, np.float32)
    reference = np.asarray(reference, np.float32)
    valid = np.ones(frame.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    bf, vf = band_pass(frame, valid, inner_sigma, outer_sigma)
    br, _ = band_pass(reference, np.ones_like(valid), inner_sigma, outer_sigma)
    unclipped = (frame.max(axis=2) < bright_ceiling) & (reference.max(axis=2) < bright_ceiling)
    radius = int(np.ceil(2 * inner_sigma))
    unclipped = cv2.erode(
        unclipped.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    ).astype(bool)
    ok = vf & unclipped
    h, w = ok.shape
    sums_f, sums_r = [], []
    for y in range(0, h - tile + 1, tile):
        for x in range(0, w - tile + 1, tile):
            if not ok[y : y + tile, x : x + tile].all():
                continue
            sums_f.append(np.abs(bf[y : y + tile, x : x + tile]).sum(axis=(0, 1)))
            sums_r.append(np.abs(br[y : y + tile, x : x + tile]).sum(axis=(0, 1)))
    if len(sums_r) < min_tiles / max(top_fraction, 1e-3):
        return None
    sums_f, sums_r = np.array(sums_f), np.array(sums_r)
    gains, pixels, spreads = np.ones(3), [], []
    for c in range(3):
        strength = sums_r[:, c]
        sel = strength >= np.quantile(strength, 1.0 - top_fraction)
        sel &= strength > 1e-6
        if sel.sum() < min_tiles:
            return None
        ratio = sums_f[sel, c] / sums_r[sel, c]
        g = float(np.median(ratio))
        kept = ratio
        for _ in range(iterations):
            sd = 1.4826 * float(np.median(np.abs(kept - g)))
            kept = ratio[np.abs(ratio - g) <= max(3.0 * sd, 0.005)]
            if kept.size < min_tiles:
                break
            g = float(np.median(kept))
        gains[c] = g
        pixels.append(int(kept.size) * tile * tile)
        spreads.append(1.4826 * float(np.median(np.abs(kept - g))) if kept.size else float("nan"))
    return GainEstimate(gains, pixels, spreads)


def working_scale(width: int, height: int, working_size: int | None) -> tuple[int, int]:
    """(width, height) with the long side at most ``working_size`` (None: unchanged)."""
    if working_size is None or max(width, height) <= working_size:
        return width, height
    s = working_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def frame_gain(
    frame_linear: np.ndarray,
    H: np.ndarray,
    reference_linear: np.ndarray,
    working_size: int | None = 640,
    method: str = "contrast",
) -> GainEstimate:
    """The gain of a whole frame (linear, not yet warped; ``H`` frame -> reference) against the
    linear reference, both reduced (``INTER_AREA``) so the long side is at most
    ``working_size``: a gain is a statistic over many pixels and needs no full resolution.
    ``method``: ``contrast`` (:func:`estimate_contrast_gain`, falling back to the plain ratio
    on a featureless image) or ``ratio`` (:func:`estimate_gain`)."""
    h, w = reference_linear.shape[:2]
    size = working_scale(w, h, working_size)
    to_work = resize_transform((w, h), size)
    fh, fw = frame_linear.shape[:2]
    f_to_work = resize_transform((fw, fh), working_scale(fw, fh, working_size))
    small_frame = cv2.resize(
        frame_linear, working_scale(fw, fh, working_size), interpolation=cv2.INTER_AREA
    )
    small_ref = cv2.resize(reference_linear, size, interpolation=cv2.INTER_AREA)
    Hw = to_work @ np.asarray(H, np.float64) @ np.linalg.inv(f_to_work)
    warped, valid = warp_to_reference(small_frame, Hw, size)
    if method == "contrast":
        estimate = estimate_contrast_gain(warped, small_ref, valid)
        if estimate is not None:
            estimate.method = "contrast"
            return estimate
    estimate = estimate_gain(warped, small_ref, valid)
    estimate.method = "ratio"
    return estimate


__all__ = [
    "srgb_to_linear",
    "linear_to_srgb",
    "srgb_slope",
    "ToneCurve",
    "tone_curve_for",
    "vignette_at",
    "GainEstimate",
    "estimate_gain",
    "estimate_contrast_gain",
    "band_pass",
    "frame_gain",
    "working_scale",
]
