"""Warping an image through a homography with a choice of kernel: :func:`warp_image`.

Why: every texture pixel used to be resampled twice, bilinearly each time (frame -> reference,
then reference -> texture). A bilinear sample is a low-pass filter (a half-pixel offset halves
the highest frequency's amplitude), so two of them visibly soften the texture. Longer kernels
keep the detail but ring at sharp edges (grout lines between tiles), and a per-pixel minimum
picks up every undershoot. ``sharp`` is Lanczos with an anti-ringing clamp: each output is
clamped to the range of the 2 x 2 source pixels that bilinear interpolation would blend there,
so it is as sharp as Lanczos on smooth detail and never leaves the local range at an edge.

Kernels (``kernel``):

- ``bilinear``: ``cv2.INTER_LINEAR``, exactly :func:`difftex.geometry.warp_to_reference`.
- ``bicubic``: ``cv2.INTER_CUBIC`` (a = -0.75).
- ``lanczos``: ``cv2.INTER_LANCZOS4`` (8 x 8 taps).
- ``sharp``: ``lanczos`` clamped per channel to [min, max] of the bilinear neighbourhood
  (:func:`clamp_to_neighbourhood`; the slow per-pixel definition is
  :func:`clamp_to_neighbourhood_reference`).

Validity is the bilinear rule of ``warp_to_reference`` for every kernel: a destination pixel is
valid when its bilinear footprint lies entirely inside the source (a warped all-ones image is 1
there). The longer kernels read up to 4 px beyond that footprint; they see the source's border
pixels repeated (``BORDER_REPLICATE``) rather than black, so a valid pixel near the source's
edge is not darkened. Non-bilinear results are 0 where not valid.

Prefilter (``prefilter``): where the warp minifies (the destination has fewer pixels than the
source along some direction) a point sample aliases. The local minification ``m`` is the larger
singular value of the Jacobian of the destination -> source map (source px per destination px),
so the scale is ``s = 1 / m``; the source is blurred with a Gaussian of
``sigma = 0.5 sqrt(m^2 - 1)`` source px (a destination pixel's footprint, about 0.5 destination
px sd, less the half pixel the interpolation already integrates). The blur is isotropic at the
larger minification (a tilted view's other direction is blurred a little more than it needs).
When ``sigma`` varies across the destination (a strongly tilted frame), the source is blurred at
a few levels (:func:`prefilter_levels`: zero, then geometric steps of at most a factor 2, at most
:data:`MAX_LEVELS`), each is warped, and every pixel blends the two levels that bracket its own
``sigma`` linearly. Pixels whose ``sigma`` is below :data:`MIN_SIGMA` take the unblurred level:
a near 1:1 warp is not softened at all.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from difftex.geometry import warp_to_reference

KERNELS = ("bilinear", "bicubic", "lanczos", "sharp")
_FLAGS = {
    "bicubic": cv2.INTER_CUBIC,
    "lanczos": cv2.INTER_LANCZOS4,
    "sharp": cv2.INTER_LANCZOS4,
}
#: a prefilter below this sd (source px; a minification under about 1.12) is not applied: it
#: would cost a warp per level for a blur that hardly changes the result
MIN_SIGMA = 0.25
#: at most this many blur levels per warp (each costs one blur and one warp of the source)
MAX_LEVELS = 4
#: sds that vary less than this factor over the destination are blurred at one level (the top)
SINGLE_SPREAD = 1.25
#: the Jacobian is evaluated on a grid of this many points a side to choose the levels
GRID = 17


def _inverse(H) -> np.ndarray:
    G = np.linalg.inv(np.asarray(H, np.float64))
    return G / G[2, 2]


def source_points(H, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates (float64) of destination pixels ``(xs, ys)`` under ``H`` (source ->
    destination), OpenCV pixel-centre convention."""
    G = _inverse(H)
    w = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return (G[0, 0] * xs + G[0, 1] * ys + G[0, 2]) / w, (G[1, 0] * xs + G[1, 1] * ys + G[1, 2]) / w


def minification_map(H, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Source px per destination px along the most minified direction at destination pixels
    ``(xs, ys)``: the larger singular value of the Jacobian of the destination -> source map."""
    G = _inverse(H)
    w = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    qx = (G[0, 0] * xs + G[0, 1] * ys + G[0, 2]) / w
    qy = (G[1, 0] * xs + G[1, 1] * ys + G[1, 2]) / w
    a = (G[0, 0] - qx * G[2, 0]) / w
    b = (G[0, 1] - qx * G[2, 1]) / w
    c = (G[1, 0] - qy * G[2, 0]) / w
    d = (G[1, 1] - qy * G[2, 1]) / w
    frob = a * a + b * b + c * c + d * d
    det = a * d - b * c
    disc = np.sqrt(np.maximum(frob * frob - 4 * det * det, 0.0))
    return np.sqrt(np.maximum((frob + disc) / 2.0, 0.0))


def prefilter_sigma(minification: np.ndarray) -> np.ndarray:
    """Gaussian sd (source px) against aliasing at a minification ``m``: 0.5 sqrt(m^2 - 1),
    0 where the warp magnifies."""
    m = np.asarray(minification, np.float64)
    return 0.5 * np.sqrt(np.maximum(m * m - 1.0, 0.0))


def _region_sigmas(H, src_shape, dsize) -> np.ndarray:
    """Prefilter sds on a grid over the destination pixels that map inside the source."""
    width, height = int(dsize[0]), int(dsize[1])
    gx, gy = np.meshgrid(
        np.linspace(0, max(width - 1, 0), GRID), np.linspace(0, max(height - 1, 0), GRID)
    )
    qx, qy = source_points(H, gx, gy)
    sh, sw = src_shape[:2]
    inside = (qx >= -0.5) & (qx <= sw - 0.5) & (qy >= -0.5) & (qy <= sh - 0.5)
    sigma = prefilter_sigma(minification_map(H, gx, gy))
    return sigma[inside] if inside.any() else sigma.ravel()


def prefilter_levels(H, src_shape, dsize) -> tuple[float, ...]:
    """The blur levels (source px sd, ascending) :func:`warp_image` uses for ``H`` onto a
    ``dsize = (width, height)`` destination: empty when the warp nowhere minifies by more than
    :data:`MIN_SIGMA`; else 0 (when some pixel needs no blur) then geometric steps of at most 2
    up to the largest sd, at most :data:`MAX_LEVELS` in all (the steps widen to fit); one level
    at the largest sd when they vary by less than :data:`SINGLE_SPREAD`."""
    sigma = _region_sigmas(H, src_shape, dsize)
    top = float(sigma.max(initial=0.0))
    if top < MIN_SIGMA:
        return ()
    low = float(sigma.min())
    levels: list[float] = []
    if low < MIN_SIGMA:
        levels.append(0.0)
        low = max(MIN_SIGMA, top / 2 ** (MAX_LEVELS - 2))
    else:
        low = max(low, top / 2 ** (MAX_LEVELS - 1))
    room = MAX_LEVELS - len(levels)
    # a spread under SINGLE_SPREAD takes one level at the largest sd
    steps = 0 if top <= low * SINGLE_SPREAD else math.ceil(math.log2(top / low) - 1e-9)
    steps = min(max(steps, 0), room - 1)
    if steps == 0:
        levels.append(top)
    else:
        levels += [float(low * (top / low) ** (k / steps)) for k in range(steps + 1)]
    return tuple(levels)


def blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of sd ``sigma`` px (truncated at 3 sd), border pixels repeated."""
    if sigma <= 0:
        return image
    radius = max(1, int(math.ceil(3.0 * sigma)))
    return cv2.GaussianBlur(
        image, (2 * radius + 1, 2 * radius + 1), sigma, sigma, borderType=cv2.BORDER_REPLICATE
    )


# --------------------------------------------------------------------------- anti-ringing clamp


def neighbourhood_range(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel, per-channel (min, max) of the 2 x 2 block whose top-left pixel it is:
    ``lo[y, x] = min(image[y:y+2, x:x+2])`` (pixels beyond the last row/column do not count)."""
    element = np.ones((2, 2), np.uint8)
    # anchor (0, 0): the element covers (x, y) .. (x+1, y+1); the default border value of
    # erode/dilate is neutral (+inf / -inf), so the image edge takes the pixels that exist
    lo = cv2.erode(image, element, anchor=(0, 0))
    hi = cv2.dilate(image, element, anchor=(0, 0))
    return lo.reshape(image.shape), hi.reshape(image.shape)


def clamp_to_neighbourhood(values: np.ndarray, source: np.ndarray, H, r0: int = 0) -> np.ndarray:
    """``values`` (destination H x W x C, warped from ``source`` by ``H``) clamped per channel to
    the range of the 2 x 2 source pixels around each pixel's source point ``q``:
    ``floor(q)`` .. ``floor(q) + 1`` on each axis (indices clipped to the image). ``r0`` is the
    destination row of ``values``' first row. The fast path: the 2 x 2 range images
    (:func:`neighbourhood_range`) gathered at ``floor(q)``; equal to
    :func:`clamp_to_neighbourhood_reference`."""
    h, w = values.shape[:2]
    sh, sw = source.shape[:2]
    lo, hi = neighbourhood_range(source)
    if lo.ndim == 2:
        lo, hi = lo[..., None], hi[..., None]
    ys, xs = np.mgrid[r0 : r0 + h, 0:w].astype(np.float64)
    qx, qy = source_points(H, xs, ys)
    ix = np.clip(np.floor(np.nan_to_num(qx, nan=-1.0, posinf=sw, neginf=-1.0)), 0, sw - 1)
    iy = np.clip(np.floor(np.nan_to_num(qy, nan=-1.0, posinf=sh, neginf=-1.0)), 0, sh - 1)
    # a floor of -1 (the half pixel before the first) belongs to the block at 0, like the
    # last index belongs to the (cut) block at the last pixel
    ix, iy = ix.astype(np.intp), iy.astype(np.intp)
    out = np.clip(values.reshape(h, w, -1), lo[iy, ix], hi[iy, ix])
    return out.reshape(values.shape)


def clamp_to_neighbourhood_reference(
    values: np.ndarray, source: np.ndarray, H, r0: int = 0
) -> np.ndarray:
    """Slow per-pixel definition of :func:`clamp_to_neighbourhood` (for the tests)."""
    G = _inverse(H)
    src = source.reshape(source.shape[0], source.shape[1], -1).astype(np.float64)
    sh, sw = src.shape[:2]
    vals = values.reshape(values.shape[0], values.shape[1], -1)
    out = np.empty_like(vals)
    for y in range(vals.shape[0]):
        for x in range(vals.shape[1]):
            p = G @ np.array([x, y + r0, 1.0])
            wq = p[2] if abs(p[2]) >= 1e-12 else 1e-12
            fx = math.floor(p[0] / wq) if np.isfinite(p[0] / wq) else -1
            fy = math.floor(p[1] / wq) if np.isfinite(p[1] / wq) else -1
            x0 = min(max(fx, 0), sw - 1)
            y0 = min(max(fy, 0), sh - 1)
            block = src[y0 : min(y0 + 2, sh), x0 : min(x0 + 2, sw)].reshape(-1, src.shape[2])
            out[y, x] = np.clip(vals[y, x], block.min(axis=0), block.max(axis=0))
    return out.reshape(values.shape)


# --------------------------------------------------------------------------- the warp


def _warp_values(image: np.ndarray, H, dsize, kernel: str) -> np.ndarray:
    values = cv2.warpPerspective(
        image, H, dsize, flags=_FLAGS[kernel], borderMode=cv2.BORDER_REPLICATE
    ).reshape((dsize[1], dsize[0]) + image.shape[2:])
    if kernel == "sharp":
        values = clamp_to_neighbourhood(values, image, H)
    return values


def _bilinear_values(image: np.ndarray, H, dsize) -> np.ndarray:
    return cv2.warpPerspective(
        image, H, dsize, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    ).reshape((dsize[1], dsize[0]) + image.shape[2:])


def warp_image(
    image: np.ndarray,
    H,
    dsize: tuple[int, int],
    kernel: str = "bilinear",
    prefilter: bool = True,
    levels: tuple[float, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``image`` warped by ``H`` (3 x 3, source px -> destination px, as
    ``cv2.warpPerspective``) onto a ``dsize = (width, height)`` destination: ``(warped float32,
    valid bool (height, width))`` (module doc for kernels, validity and the prefilter).

    ``levels`` overrides the prefilter's blur levels (:func:`prefilter_levels`), e.g. to give
    every band of a destination processed in pieces the levels of the whole. With no blur to
    apply, ``kernel="bilinear"`` is exactly :func:`~difftex.geometry.warp_to_reference`.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, not {kernel!r}")
    H = np.asarray(H, np.float64)
    dsize = (int(dsize[0]), int(dsize[1]))
    if prefilter and levels is None:
        levels = prefilter_levels(H, image.shape, dsize)
    if not prefilter or not levels or max(levels) < MIN_SIGMA:
        levels = ()
    if kernel == "bilinear" and not levels:
        warped, valid = warp_to_reference(image, H, dsize)
        return np.asarray(warped, np.float32), valid
    src = np.asarray(image, np.float32)
    _, valid = warp_to_reference(np.zeros(src.shape[:2], np.uint8), H, dsize)

    def one(level: float) -> np.ndarray:
        blurred = blur(src, level)
        if kernel == "bilinear":
            return _bilinear_values(blurred, H, dsize)
        return _warp_values(blurred, H, dsize, kernel)

    if len(levels) <= 1:
        out = one(levels[0] if levels else 0.0)
    else:
        ys, xs = np.mgrid[0 : dsize[1], 0 : dsize[0]].astype(np.float64)
        sigma = prefilter_sigma(minification_map(H, xs, ys))
        sigma = np.where(sigma < MIN_SIGMA, 0.0, sigma)
        grid = np.asarray(levels, np.float64)
        pos = np.interp(sigma, grid, np.arange(len(grid), dtype=np.float64))
        out = np.zeros((dsize[1], dsize[0]) + src.shape[2:], np.float32)
        for k, level in enumerate(levels):
            weight = np.clip(1.0 - np.abs(pos - k), 0.0, 1.0).astype(np.float32)
            if not weight.any():
                continue
            if out.ndim == 3:
                weight = weight[..., None]
            out += weight * one(level)
    if kernel != "bilinear":
        out = np.where(valid.reshape(valid.shape + (1,) * (out.ndim - 2)), out, 0.0)
    return out.astype(np.float32, copy=False), valid


__all__ = [
    "KERNELS",
    "MIN_SIGMA",
    "MAX_LEVELS",
    "warp_image",
    "prefilter_levels",
    "prefilter_sigma",
    "minification_map",
    "source_points",
    "blur",
    "neighbourhood_range",
    "clamp_to_neighbourhood",
    "clamp_to_neighbourhood_reference",
]
