"""Quality metrics against ground truth (docs/DESIGN.md section 4).

One module, shared by the tests, the benchmarks and ``report.json``, so that a number means the
same thing wherever it is printed.

Conventions
-----------
* **Scale.** Every figure is on the 8-bit scale 0..255, averaged over channels. Inputs may be
  float images in [0, 1] (difftex's working format, scaled by 255), ``uint8`` (taken as is) or
  ``uint16`` (divided by 257, so 65535 -> 255); H x W x 3 BGR or H x W grey. Arithmetic is float64
  (converted in bands of rows: :func:`_bands`). :func:`compute_metrics` reads the truth as stored
  (:meth:`difftex.capture.Truth.load_stored`), so 8-bit levels are exact integers.
* **Corners.** ``material_corners`` are reference-image points (OpenCV coordinates: the centre of
  the top-left pixel is (0, 0)) of the texture's corners (0, 0), (W, 0), (W, H), (0, H), i.e. of
  the material's *edges*. A pixel belongs to the quad when its centre lies strictly inside the
  polygon; eroding by ``e`` px keeps the centres farther than ``e`` from every edge
  (:func:`quad_mask`), an exact sub-pixel test, not a morphological one.
* **Orientation.** A rectangle has no preferred first corner, so a fitted quad may start at any of
  the true corners. Shift ``s`` means ``fitted[i]`` matches ``true[(i + s) % 4]``; the texture
  made from it is the truth turned by ``np.rot90(truth, s)`` (90 degrees counter-clockwise per
  step, as displayed). Texture scores take the best of the four; mirrored orders are not tried
  (a fitter that reverses the winding is wrong and ``corner_error_px`` shows it).
* **SSIM** is Wang et al. (2004): Gaussian window sigma 1.5 (11 x 11), K1 = 0.01, K2 = 0.03,
  L = 255, population (co)variances, computed per channel and averaged over channels and over the
  pixels whose whole window lies in the scored region.
* **PSNR** is ``10 log10(255^2 / MSE)``, capped at :data:`PSNR_CAP_DB` so that identical
  images give a finite, JSON-able number.

:func:`compute_metrics` is the entry point for reports; the other functions are pure, take
numpy arrays and return plain Python floats.
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import repeat

import cv2
import numpy as np

from .errors import DifftexError

#: pixels within this distance of the true quad's edges are left out of image-space scores
DEFAULT_ERODE_PX = 3.0
#: fraction of the texture's width/height left out on each side by the aligned texture score
DEFAULT_BORDER_FRAC = 0.05
#: a pixel counts as highlight when the reference frame exceeds the diffuse truth by more
DEFAULT_HIGHLIGHT_LEVELS = 10.0
#: the ECC refinement runs on a pyramid whose finest level has at most this many pixels on its
#: longer side (a 1000 x 750 texture is aligned at 500 x 375: ~0.1 s, ~0.01 px accuracy there)
DEFAULT_ECC_MAX_SIDE = 640
#: coarsest ECC level: the pyramid halves down to no less than this longer side
ECC_MIN_SIDE = 96
#: an ECC result that moves a texture corner by more than this fraction of the texture's
#: diagonal is taken as diverged (a real misfit of that size is not a radiometric question)
ECC_MAX_DISPLACEMENT_FRAC = 0.1
PSNR_CAP_DB = 100.0
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5  # 11 x 11 window
SSIM_K1, SSIM_K2 = 0.01, 0.03
#: rows per band of :func:`_ssim_map`
SSIM_BAND_ROWS = 128
#: rows per band of the other image-space scores (:func:`_bands`)
LEVEL_BAND_ROWS = 64

METRIC_KEYS = (
    "diffuse_mse",
    "texture_mse",
    "texture_mse_aligned",
    "corner_error_px",
    "diffuse_psnr",
    "texture_psnr",
    "texture_ssim",
    "diffuse_ssim",
    "highlight_residual",
    "highlight_residual_reference",
    "highlight_pixels",
    "floor_mse",
    "diffuse_mse_floor",
    "texture_floor_mse",
)


# ---------------------------------------------------------------------------- basics


def to_levels(image: np.ndarray) -> np.ndarray:
    """``image`` as float64 on the 8-bit scale 0..255 (see the module's conventions)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image.astype(np.float64)
    if image.dtype == np.uint16:
        return image.astype(np.float64) * (255.0 / 65535.0)
    if np.issubdtype(image.dtype, np.floating):
        return image.astype(np.float64) * 255.0
    raise TypeError(f"unsupported image dtype {image.dtype} (use float [0,1], uint8 or uint16)")


def _channels(levels: np.ndarray) -> np.ndarray:
    """H x W x C view of an H x W or H x W x C array."""
    return levels[:, :, None] if levels.ndim == 2 else levels


def _check_same_shape(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ, {a.shape} vs {b.shape}")


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared error over ``mask`` (bool H x W; all pixels if None) and channels, 0..255."""
    a, b = _channels(np.asarray(a)), _channels(np.asarray(b))
    _check_same_shape(a, b, "mse")
    if mask is not None:
        if mask.shape != a.shape[:2]:
            raise ValueError(f"mse: mask is {mask.shape}, images are {a.shape[:2]}")
        if not mask.any():
            raise ValueError("mse: the mask selects no pixel")
    total, count = 0.0, 0
    for rows in _bands(a.shape[0]):
        diff = to_levels(a[rows]) - to_levels(b[rows])
        squares = np.square(diff, out=diff).sum(axis=2)  # per pixel, over the channels
        # summed row by row over the mask, in row order: a window round the mask gives the
        # whole image's figure bit for bit (rows without masked pixels add an exact 0)
        for row, keep in zip(squares, mask[rows] if mask is not None else repeat(None)):
            picked = row if keep is None else row[keep]
            total += float(picked.sum())
            count += picked.size
    return total / (count * a.shape[2])


def _bands(height: int, rows: int | None = None):
    """Row slices of :data:`LEVEL_BAND_ROWS` rows covering ``height``: the image-space scores
    convert each band to float64 levels in turn, so that no float64 copy of a whole frame is
    written to fresh memory (at 5 MP a full copy is 120 MB, and writing it costs more than the
    arithmetic); sums over bands equal the whole image's to rounding."""
    step = rows or LEVEL_BAND_ROWS
    for r0 in range(0, height, step):
        yield slice(r0, min(height, r0 + step))


def psnr(mse_value: float, peak: float = 255.0) -> float:
    """PSNR in dB of an MSE on the 0..255 scale, capped at :data:`PSNR_CAP_DB`."""
    if mse_value <= peak * peak * 10.0 ** (-PSNR_CAP_DB / 10.0):
        return PSNR_CAP_DB
    return float(10.0 * math.log10(peak * peak / mse_value))


# ---------------------------------------------------------------------------- quad region


def _as_corners(corners) -> np.ndarray:
    c = np.asarray(corners, dtype=np.float64)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"corners must be 4 finite (x, y) points, got shape {c.shape}")
    return c


def quad_mask(shape: tuple[int, ...], corners, erode_px: float = 0.0) -> np.ndarray:
    """Pixels (bool H x W) whose centres lie inside the quad and farther than ``erode_px``
    from its boundary.

    Inside is the even-odd rule on pixel centres; the distance is to the nearest edge segment,
    so the test is exact at sub-pixel precision for any simple quad, convex or not, either winding.
    The same mask is asked for several times per report (each image-space score, and the
    floor's): the last few are kept (:func:`_quad_mask_cached`) and returned as copies.
    """
    c = _as_corners(corners)
    key = (int(shape[0]), int(shape[1]), c.tobytes(), float(erode_px))
    return _quad_mask_cached(*key).copy()


@functools.lru_cache(maxsize=4)
def _quad_mask_cached(h: int, w: int, corner_bytes: bytes, erode_px: float) -> np.ndarray:
    c = np.frombuffer(corner_bytes, dtype=np.float64).reshape(4, 2)
    mask = np.zeros((h, w), dtype=bool)
    x0 = max(int(math.floor(c[:, 0].min())), 0)
    x1 = min(int(math.ceil(c[:, 0].max())), w - 1)
    y0 = max(int(math.floor(c[:, 1].min())), 0)
    y1 = min(int(math.ceil(c[:, 1].max())), h - 1)
    if x1 < x0 or y1 < y0:
        return mask
    px = np.arange(x0, x1 + 1, dtype=np.float64)[None, :]
    # in bands of rows (every operation is per pixel: the same mask, with a band's temporaries)
    for rows in _bands(y1 - y0 + 1):
        py = np.arange(y0 + rows.start, y0 + rows.stop, dtype=np.float64)[:, None]
        mask[y0 + rows.start : y0 + rows.stop, x0 : x1 + 1] = _quad_rows(c, px, py, erode_px)
    return mask


def _quad_rows(c: np.ndarray, px: np.ndarray, py: np.ndarray, erode_px: float) -> np.ndarray:
    """:func:`quad_mask` on the pixel centres ``px`` (1 x W) x ``py`` (H x 1)."""
    inside = np.zeros((py.shape[0], px.shape[1]), dtype=bool)
    dist2 = np.full(inside.shape, np.inf)
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        # even-odd crossing of a ray towards +x
        crosses = (ay > py) != (by > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = ax + (py - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (px < x_at)
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        t = (
            np.zeros(1)
            if length2 == 0
            else np.clip(((px - ax) * ex + (py - ay) * ey) / length2, 0.0, 1.0)
        )
        dx, dy = px - (ax + t * ex), py - (ay + t * ey)
        dist2 = np.minimum(dist2, dx * dx + dy * dy)
    return inside & (dist2 > max(float(erode_px), 0.0) ** 2)


# ---------------------------------------------------------------------------- SSIM


def _ssim_map(a: np.ndarray, b: np.ndarray, levels=to_levels) -> np.ndarray:
    """Per-pixel SSIM averaged over channels (images in, as :func:`to_levels` takes them,
    converted band by band by ``levels``; H x W out)."""
    a, b = _channels(a), _channels(b)
    c1 = (SSIM_K1 * 255.0) ** 2
    c2 = (SSIM_K2 * 255.0) ** 2
    k = 2 * SSIM_RADIUS + 1

    def blur(x):
        return cv2.GaussianBlur(x, (k, k), SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)

    h = a.shape[0]
    total = np.zeros(a.shape[:2])
    # in bands of rows, each read with the window's radius of rows round it: a pixel's blurred
    # values need only those, so the map is the whole image's, bit for bit, with a band's
    # temporaries instead of a dozen full-size float64 planes
    for r0 in range(0, h, SSIM_BAND_ROWS):
        r1 = min(h, r0 + SSIM_BAND_ROWS)
        h0, h1 = max(0, r0 - SSIM_RADIUS), min(h, r1 + SSIM_RADIUS)
        keep = slice(r0 - h0, r1 - h0)
        for ch in range(a.shape[2]):
            x = np.ascontiguousarray(levels(a[h0:h1, :, ch]), dtype=np.float64)
            y = np.ascontiguousarray(levels(b[h0:h1, :, ch]), dtype=np.float64)
            mx, my = blur(x), blur(y)
            sxx = blur(x * x) - mx * mx
            syy = blur(y * y) - my * my
            sxy = blur(x * y) - mx * my
            numerator = (2 * mx * my + c1) * (2 * sxy + c2)
            total[r0:r1] += (numerator / ((mx * mx + my * my + c1) * (sxx + syy + c2)))[keep]
    return total / a.shape[2]


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM of two images (1 for identical), over ``mask`` if given.

    Only pixels whose 11 x 11 window lies inside the image count (as in the reference
    implementation, which crops the border); ``mask`` further restricts the averaged pixels and
    should itself stay :data:`SSIM_RADIUS` px inside the region whose content is meaningful.
    """
    a, b = np.asarray(a), np.asarray(b)
    to_levels(a[:1, :1]), to_levels(b[:1, :1])  # refuse unsupported dtypes before the work
    return _ssim(a, b, mask, to_levels)


def _ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None, levels) -> float:
    """:func:`ssim` of images that ``levels`` turns into levels (:func:`to_levels`, or the
    identity for images in levels already)."""
    _check_same_shape(a, b, "ssim")
    h, w = a.shape[:2]
    if min(h, w) <= 2 * SSIM_RADIUS:
        raise ValueError(f"ssim: image of {w}x{h} is smaller than the 11x11 window")
    valid = np.zeros((h, w), dtype=bool)
    valid[SSIM_RADIUS : h - SSIM_RADIUS, SSIM_RADIUS : w - SSIM_RADIUS] = True
    if mask is not None:
        if mask.shape != (h, w):
            raise ValueError(f"ssim: mask is {mask.shape}, images are {(h, w)}")
        valid &= mask
    if not valid.any():
        raise ValueError("ssim: no pixel to score")
    ys, xs = np.nonzero(valid)
    y0, y1 = max(ys.min() - SSIM_RADIUS, 0), min(ys.max() + SSIM_RADIUS + 1, h)
    x0, x1 = max(xs.min() - SSIM_RADIUS, 0), min(xs.max() + SSIM_RADIUS + 1, w)
    smap = _ssim_map(a[y0:y1, x0:x1], b[y0:y1, x0:x1], levels)
    return float(smap[valid[y0:y1, x0:x1]].mean())


def _as_is(levels: np.ndarray) -> np.ndarray:
    return levels


# ---------------------------------------------------------------------------- image space


def diffuse_mse(
    diffuse: np.ndarray, truth: np.ndarray, corners, erode_px: float = DEFAULT_ERODE_PX
) -> float:
    """MSE of the diffuse image against ``diffuse_reference`` inside the true quad, eroded."""
    return mse(diffuse, truth, quad_mask(np.shape(truth), corners, erode_px))


def diffuse_ssim(
    diffuse: np.ndarray, truth: np.ndarray, corners, erode_px: float = DEFAULT_ERODE_PX
) -> float:
    """SSIM inside the true quad eroded by ``erode_px`` plus the window radius, so that no
    window reaches the background."""
    return ssim(diffuse, truth, quad_mask(np.shape(truth), corners, erode_px + SSIM_RADIUS))


def highlight_mask(
    truth: np.ndarray,
    reference_frame: np.ndarray,
    corners,
    threshold: float = DEFAULT_HIGHLIGHT_LEVELS,
    erode_px: float = DEFAULT_ERODE_PX,
) -> np.ndarray:
    """Pixels inside the eroded true quad where the reference frame exceeds the diffuse truth
    by more than ``threshold`` levels (mean over channels): the highlights a method must remove."""
    t, r = np.asarray(truth), np.asarray(reference_frame)
    _check_same_shape(t, r, "highlight_mask")
    excess = np.empty(t.shape[:2], bool)
    for rows in _bands(t.shape[0]):
        excess[rows] = _channels(to_levels(r[rows]) - to_levels(t[rows])).mean(axis=2) > threshold
    return quad_mask(t.shape, corners, erode_px) & excess


def highlight_residual(
    diffuse: np.ndarray,
    truth: np.ndarray,
    reference_frame: np.ndarray,
    corners,
    threshold: float = DEFAULT_HIGHLIGHT_LEVELS,
    erode_px: float = DEFAULT_ERODE_PX,
) -> float:
    """Mean of ``max(diffuse - truth, 0)`` (levels, per channel) over the highlight pixels.

    What is left of the specular highlights; 0 when there are none. Passing the reference frame
    as ``diffuse`` gives the highlight strength before any processing.
    """
    mask = highlight_mask(truth, reference_frame, corners, threshold, erode_px)
    if not mask.any():
        return 0.0
    d, t = np.asarray(diffuse), np.asarray(truth)
    _check_same_shape(d, t, "highlight_residual")
    excess = to_levels(_channels(d)[mask]) - to_levels(_channels(t)[mask])
    return float(np.clip(excess, 0.0, None).mean())


# ---------------------------------------------------------------------------- corners


def best_corner_shift(corners, true_corners) -> tuple[int, float]:
    """(s, mean distance) for the cyclic shift s minimising the mean of
    ``|corners[i] - true_corners[(i + s) % 4]|``."""
    c, t = _as_corners(corners), _as_corners(true_corners)
    errors = [float(np.linalg.norm(c - np.roll(t, -s, axis=0), axis=1).mean()) for s in range(4)]
    s = int(np.argmin(errors))
    return s, errors[s]


def corner_error(corners, true_corners) -> float:
    """Mean corner distance in reference pixels, best cyclic shift."""
    return best_corner_shift(corners, true_corners)[1]


# ---------------------------------------------------------------------------- texture space


def _resize(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Resample (pixel-edge to pixel-edge, as cv2.resize does): area when shrinking."""
    h, w = image.shape[:2]
    if (w, h) == size_wh:
        return image
    shrink = size_wh[0] <= w and size_wh[1] <= h
    out = cv2.resize(image, size_wh, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out.reshape(size_wh[1], size_wh[0], *image.shape[2:])


def oriented_truth(truth_texture: np.ndarray, k: int, size_wh: tuple[int, int]) -> np.ndarray:
    """The truth turned by ``np.rot90(., k)`` and resampled to ``size_wh`` (levels, float64)."""
    return _turn_and_resize(to_levels(truth_texture), k, size_wh)


def _turn_and_resize(levels: np.ndarray, k: int, size_wh: tuple[int, int]) -> np.ndarray:
    return _resize(np.ascontiguousarray(np.rot90(levels, k)), size_wh)


def _mse_levels(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """:func:`mse` of two images already in levels (band by band likewise)."""
    a, b = _channels(a), _channels(b)
    _check_same_shape(a, b, "texture")
    total, count = 0.0, 0
    for rows in _bands(a.shape[0]):
        diff = a[rows] - b[rows] if mask is None else a[rows][mask[rows]] - b[rows][mask[rows]]
        total += float(np.square(diff, out=diff).sum())
        count += diff.size
    return total / count


def best_texture_rotation(texture: np.ndarray, truth_texture: np.ndarray) -> tuple[int, float]:
    """(k, MSE) for the quarter turn k of the truth that best matches ``texture``."""
    return _best_rotation(to_levels(texture), to_levels(truth_texture))


def _best_rotation(tex: np.ndarray, truth: np.ndarray) -> tuple[int, float]:
    """:func:`best_texture_rotation` of images in levels."""
    size = (tex.shape[1], tex.shape[0])
    scores = [_mse_levels(tex, _turn_and_resize(truth, k, size)) for k in range(4)]
    k = int(np.argmin(scores))
    return k, scores[k]


def texture_mse(texture: np.ndarray, truth_texture: np.ndarray) -> float:
    """MSE of the texture against the truth resampled to its size, best of the four
    orientations (charges geometric and radiometric error alike)."""
    return best_texture_rotation(texture, truth_texture)[1]


def texture_ssim(
    texture: np.ndarray, truth_texture: np.ndarray, rotation: int | None = None
) -> float:
    """SSIM against the truth in its best orientation (or quarter turn ``rotation``),
    resampled, not aligned: the companion of :func:`texture_mse`."""
    if rotation is None:
        rotation = best_texture_rotation(texture, truth_texture)[0]
    tex = to_levels(texture)
    truth_k = oriented_truth(truth_texture, rotation, (tex.shape[1], tex.shape[0]))
    return _ssim(tex, truth_k, None, _as_is)


def interior_mask(shape: tuple[int, ...], border_frac: float = DEFAULT_BORDER_FRAC) -> np.ndarray:
    """True except for ``border_frac`` of the width/height on each side."""
    h, w = int(shape[0]), int(shape[1])
    bx, by = int(round(border_frac * w)), int(round(border_frac * h))
    mask = np.zeros((h, w), dtype=bool)
    mask[by : h - by, bx : w - bx] = True
    return mask


@dataclass
class TextureAlignment:
    """The truth turned (``rotation`` quarter turns), resampled and warped onto the texture.

    ``homography`` maps texture pixels to pixels of the turned, resampled truth (ECC's
    convention: ``aligned = warpPerspective(truth, H, WARP_INVERSE_MAP)``); identity when ECC
    failed, in which case ``converged`` is False and ``reason`` says why.
    """

    rotation: int
    aligned: np.ndarray  # levels, float64, texture size
    homography: np.ndarray = field(default_factory=lambda: np.eye(3))
    converged: bool = False
    correlation: float | None = None
    reason: str | None = None
    ecc_size: tuple[int, int] | None = None  # (w, h) of the finest ECC level

    def info(self) -> dict:
        """JSON-able summary for reports."""
        return {
            "rotation_deg": 90 * self.rotation,
            "converged": self.converged,
            "correlation": self.correlation,
            "reason": self.reason,
            "ecc_size": list(self.ecc_size) if self.ecc_size else None,
            "homography": [[float(v) for v in row] for row in self.homography],
        }


def _grey(levels: np.ndarray) -> np.ndarray:
    g = levels if levels.ndim == 2 else levels.mean(axis=2)
    return (g / 255.0).astype(np.float32)


def _level_transform(sx: float, sy: float) -> np.ndarray:
    """Coarse -> fine pixel coordinates for a resize by (sx, sy) (pixel-centre convention)."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def ecc_homography(
    template_grey: np.ndarray,
    input_grey: np.ndarray,
    max_side: int = DEFAULT_ECC_MAX_SIDE,
    iterations: int = 100,
    eps: float = 1e-6,
) -> tuple[np.ndarray, float, tuple]:
    """Coarse-to-fine ``cv2.findTransformECC`` (MOTION_HOMOGRAPHY) from identity.

    Returns (H at full resolution, final correlation, (w, h) of the finest level). Raises
    ``cv2.error`` when ECC does not converge (OpenCV's own signal).
    """
    h, w = template_grey.shape
    scale = min(1.0, max_side / max(h, w))
    sizes = [(max(int(round(w * scale)), 1), max(int(round(h * scale)), 1))]
    while max(sizes[-1]) // 2 >= ECC_MIN_SIDE:
        sizes.append((sizes[-1][0] // 2, sizes[-1][1] // 2))
    sizes.reverse()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    warp = np.eye(3, dtype=np.float32)
    prev = None
    corr = float("nan")
    for size in sizes:
        if prev is not None:
            t = _level_transform(size[0] / prev[0], size[1] / prev[1])
            warp = (t @ warp.astype(np.float64) @ np.linalg.inv(t)).astype(np.float32)
            warp /= warp[2, 2]
        tmpl = _resize(template_grey, size)
        inp = _resize(input_grey, size)
        corr, warp = cv2.findTransformECC(tmpl, inp, warp, cv2.MOTION_HOMOGRAPHY, criteria, None, 5)
        prev = size
    t = _level_transform(w / prev[0], h / prev[1])
    full = t @ warp.astype(np.float64) @ np.linalg.inv(t)
    return full / full[2, 2], float(corr), prev


def align_truth_to_texture(
    texture: np.ndarray,
    truth_texture: np.ndarray,
    max_side: int = DEFAULT_ECC_MAX_SIDE,
    rotation: int | None = None,
) -> TextureAlignment:
    """Best quarter turn of the truth (unless ``rotation`` is given), then an ECC homography
    warping it onto ``texture``. Only the best unaligned turn is refined.

    ECC runs on grey (mean of channels) images downscaled to at most ``max_side`` px (see
    :data:`DEFAULT_ECC_MAX_SIDE`); the resulting homography warps the full-size colour truth.
    Non-convergence, a non-finite result or one that moves a corner by more than
    :data:`ECC_MAX_DISPLACEMENT_FRAC` of the diagonal leaves the truth unwarped.
    """
    tex = to_levels(texture)
    h, w = tex.shape[:2]
    k = best_texture_rotation(texture, truth_texture)[0] if rotation is None else rotation
    return _align_truth(tex, oriented_truth(truth_texture, k, (w, h)), k, max_side)


def _align_truth(
    tex: np.ndarray, truth_k: np.ndarray, k: int, max_side: int = DEFAULT_ECC_MAX_SIDE
) -> TextureAlignment:
    """:func:`align_truth_to_texture` of the texture and the truth turned by ``k`` and
    resampled to its size, both in levels."""
    h, w = tex.shape[:2]
    result = TextureAlignment(rotation=k, aligned=truth_k)
    try:
        hom, corr, ecc_size = ecc_homography(_grey(tex), _grey(truth_k), max_side)
    except cv2.error as exc:
        message = getattr(exc, "err", "") or " ".join(str(exc).split())[-160:]
        result.reason = f"ECC did not converge ({message.strip()})"
        return result
    result.correlation, result.ecc_size = corr, ecc_size
    box = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    if not np.all(np.isfinite(hom)):
        result.reason = "ECC returned a non-finite homography"
        return result
    moved = cv2.perspectiveTransform(box[None], hom)[0]
    displacement = float(np.linalg.norm(moved - box, axis=1).max())
    if not np.isfinite(displacement) or displacement > ECC_MAX_DISPLACEMENT_FRAC * math.hypot(w, h):
        result.reason = f"ECC diverged (a corner moved {displacement:.1f} px)"
        return result
    result.aligned = cv2.warpPerspective(
        truth_k,
        hom,
        (w, h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    result.aligned = result.aligned.reshape(tex.shape[:2] + truth_k.shape[2:])
    result.homography, result.converged = hom, True
    return result


def texture_mse_aligned(
    texture: np.ndarray,
    truth_texture: np.ndarray,
    border_frac: float = DEFAULT_BORDER_FRAC,
    alignment: TextureAlignment | None = None,
) -> float:
    """MSE on the interior after ECC alignment of the truth (radiometric error only; the figure
    comparable with the paper's hand-aligned MSE of 1.83). Where ECC failed, the unwarped truth
    is scored on the same interior; ``alignment.converged`` tells which."""
    if alignment is None:
        alignment = align_truth_to_texture(texture, truth_texture)
    tex = to_levels(texture)
    return _mse_levels(tex, alignment.aligned, interior_mask(tex.shape, border_frac))


# ---------------------------------------------------------------------------- entry point


def floor_metrics(
    out: dict, skip, load, truth_ref: np.ndarray, diffuse: np.ndarray | None, true_corners
) -> None:
    """``floor_mse`` and ``diffuse_mse_floor``, where the truth has ``diffuse_floor_reference``.

    The floor reference is the diffuse truth plus, per pixel, the least specular light any frame
    of the capture recorded there: that part is in every frame, so no per-pixel lower envelope
    can take it off, and its constant part no method working from the frames alone can tell
    from albedo (docs/best.md, "The specular floor, measured"). ``floor_mse`` is what it alone
    costs against ``diffuse_reference`` (a property of
    the capture, the same for every pipeline); ``diffuse_mse_floor`` is the diffuse image's MSE
    against it: the error the method leaves that the capture did not force. Both inside the true
    quad, eroded like ``diffuse_mse``.
    """
    keys = ["floor_mse", "diffuse_mse_floor"]
    floor_ref, reason = load("diffuse_floor_reference")
    if floor_ref is None:
        skip(keys, reason)
        return
    if floor_ref.shape != truth_ref.shape:
        skip(keys, f"diffuse_floor_reference is {floor_ref.shape}, truth is {truth_ref.shape}")
        return
    try:
        out["floor_mse"] = diffuse_mse(floor_ref, truth_ref, true_corners)
        if diffuse is not None:
            out["diffuse_mse_floor"] = diffuse_mse(diffuse, floor_ref, true_corners)
        else:
            skip(["diffuse_mse_floor"], "no diffuse image")
    except ValueError as exc:  # quad (nearly) outside the image
        skip(keys, str(exc))


#: margin (px) of :func:`sample_window` round the true quad: the SSIM window's radius, the
#: erosion's reach and a pixel of rounding
WINDOW_MARGIN_PX = SSIM_RADIUS + 2


def sample_window(shape: tuple[int, ...], corners) -> tuple[tuple[slice, slice], np.ndarray]:
    """The image window that holds the quad ``corners`` plus :data:`WINDOW_MARGIN_PX` (clipped
    to ``shape``) and the corners in the window's coordinates.

    Every image-space metric reads only pixels whose centres lie inside the quad (SSIM: within
    its window's radius of them), so scoring the window gives exactly the full image's figures;
    the corners move by whole pixels, which is exact in floating point."""
    c = _as_corners(corners)
    h, w = int(shape[0]), int(shape[1])
    x0 = min(max(int(math.floor(c[:, 0].min())) - WINDOW_MARGIN_PX, 0), w)
    y0 = min(max(int(math.floor(c[:, 1].min())) - WINDOW_MARGIN_PX, 0), h)
    x1 = max(min(int(math.ceil(c[:, 0].max())) + WINDOW_MARGIN_PX + 1, w), x0)
    y1 = max(min(int(math.ceil(c[:, 1].max())) + WINDOW_MARGIN_PX + 1, h), y0)
    return (slice(y0, y1), slice(x0, x1)), c - np.array([x0, y0], dtype=np.float64)


def _windowed_loader(load, window, full_shape):
    """``load`` for reference-space truth images (the floor), cut to ``window``; one of another size
    than the frame (``full_shape``) comes whole, so that the callers' shape checks still see
    the mismatch."""

    def windowed(key):
        image, reason = load(key)
        if image is not None and image.shape == full_shape:
            image = image[window]
        return image, reason

    return windowed


def _texture_metrics(texture: np.ndarray | None, load) -> tuple[dict, list, dict]:
    """:func:`compute_metrics`' texture-space scores: ``(values, [(keys, why skipped)],
    details)``; ``load(key)`` gives a truth image as stored, or None and why."""
    out: dict = {}
    skipped: list = []
    notes: dict = {}
    texture_keys = [
        "texture_mse",
        "texture_mse_aligned",
        "texture_psnr",
        "texture_ssim",
        "texture_floor_mse",
    ]
    if texture is None:
        skipped.append((texture_keys, "no texture"))
    else:
        truth_tex, reason = load("diffuse_texture")
        if truth_tex is None:
            skipped.append((texture_keys, reason))
        else:
            # each picture in levels once (texture_ssim, align_truth_to_texture and
            # texture_mse_aligned would each convert it again: at 5 MP, 44 MB a copy)
            tex, truth_levels = to_levels(texture), to_levels(truth_tex)
            k, value = _best_rotation(tex, truth_levels)
            out["texture_mse"] = value
            out["texture_psnr"] = psnr(value)
            truth_k = _turn_and_resize(truth_levels, k, (tex.shape[1], tex.shape[0]))
            del truth_levels
            out["texture_ssim"] = _ssim(tex, truth_k, None, _as_is)
            alignment = _align_truth(tex, truth_k, k)
            del truth_k
            out["texture_mse_aligned"] = _mse_levels(
                tex, alignment.aligned, interior_mask(tex.shape, DEFAULT_BORDER_FRAC)
            )
            notes["texture_alignment"] = alignment.info()
            floor_tex, why = load("diffuse_floor_texture")
            if floor_tex is None:
                skipped.append((["texture_floor_mse"], why))
            elif floor_tex.shape != truth_tex.shape:
                skipped.append(
                    (
                        ["texture_floor_mse"],
                        f"diffuse_floor_texture is {floor_tex.shape}, truth is {truth_tex.shape}",
                    )
                )
            else:  # the floor alone, on the interior texture_mse_aligned scores
                out["texture_floor_mse"] = _mse_levels(
                    to_levels(floor_tex), to_levels(truth_tex), interior_mask(truth_tex.shape)
                )
    return out, skipped, notes


def compute_metrics(
    *,
    truth,
    diffuse: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    corners=None,
    reference_frame: np.ndarray | None = None,
    details: dict | None = None,
) -> dict:
    """Every metric that the given outputs and ``truth`` (a :class:`difftex.capture.Truth`,
    or None) allow, as plain Python numbers keyed as in :data:`METRIC_KEYS`.

    ``diffuse``: diffuse.png (reference-image space); ``texture``: texture.png; ``corners``: the
    fitted quad (4 x 2, reference pixels, order of ``material_corners``); ``reference_frame``:
    the reference frame, for the highlight figures. A metric whose inputs are missing is left out;
    if ``details`` is a dict it receives why (``details["skipped"][key]``), the texture rotation
    and ECC outcome (``details["texture_alignment"]``) and the corner shift. ``highlight_pixels``
    is an int (count), every other value a float.
    """
    out: dict = {}
    notes = details if details is not None else {}
    skipped: dict[str, str] = notes.setdefault("skipped", {})

    def skip(keys, reason):
        for key in keys:
            skipped.setdefault(key, reason)

    def load(key):
        if truth is None:
            return None, "no ground truth"
        try:
            image = truth.load_stored(key)
        except DifftexError as exc:
            return None, f"truth {key} unusable: {exc}"
        return image, (None if image is not None else f"truth has no {key}")

    true_corners = None if truth is None else truth.material_corners
    corners_reason = "no ground truth" if truth is None else "truth has no material_corners"

    if corners is not None:
        if true_corners is None:
            skip(["corner_error_px"], corners_reason)
        else:
            shift, err = best_corner_shift(corners, true_corners)
            out["corner_error_px"] = err
            notes["corner_shift"] = shift
    else:
        skip(["corner_error_px"], "no fitted corners")

    pool = ThreadPoolExecutor(max_workers=1)
    texture_part = pool.submit(_texture_metrics, texture, load)
    pool.shutdown(wait=False)  # the one task runs; result() below waits for it
    image_keys = ["diffuse_mse", "diffuse_psnr", "diffuse_ssim", "highlight_residual"]
    reference_keys = ["highlight_residual_reference", "highlight_pixels"]
    floor_keys = ["floor_mse", "diffuse_mse_floor"]
    if diffuse is None and reference_frame is None:
        skip(image_keys + reference_keys + floor_keys, "no diffuse image or reference frame")
    else:
        truth_ref, reason = load("diffuse_reference")
        full_shape = None if truth_ref is None else truth_ref.shape
        if truth_ref is None or true_corners is None:
            skip(image_keys + reference_keys + floor_keys, reason or corners_reason)
        else:
            if diffuse is not None and np.shape(diffuse) != truth_ref.shape:
                skip(image_keys, f"diffuse is {np.shape(diffuse)}, truth is {truth_ref.shape}")
                diffuse = None
            if reference_frame is not None and np.shape(reference_frame) != truth_ref.shape:
                skip(
                    reference_keys + ["highlight_residual"],
                    f"reference frame is {np.shape(reference_frame)}, truth is {truth_ref.shape}",
                )
                reference_frame = None
            # every image-space score lies inside the true quad (SSIM windows a little beyond):
            # score a window round it, not the whole frame (the same pixels, the same sums, and
            # at 5 MP a fraction of the memory and time)
            window, quad = sample_window(truth_ref.shape, true_corners)
            truth_ref = truth_ref[window]
            diffuse = None if diffuse is None else diffuse[window]
            reference_frame = None if reference_frame is None else reference_frame[window]
            load_window = _windowed_loader(load, window, full_shape)
            if diffuse is not None:
                try:
                    out["diffuse_mse"] = diffuse_mse(diffuse, truth_ref, quad)
                    out["diffuse_psnr"] = psnr(out["diffuse_mse"])
                    out["diffuse_ssim"] = diffuse_ssim(diffuse, truth_ref, quad)
                except ValueError as exc:  # quad (nearly) outside the image
                    skip(["diffuse_mse", "diffuse_psnr", "diffuse_ssim"], str(exc))
            else:
                skip(image_keys, "no diffuse image")
            if reference_frame is not None:
                mask = highlight_mask(truth_ref, reference_frame, quad)
                out["highlight_pixels"] = int(mask.sum())
                out["highlight_residual_reference"] = highlight_residual(
                    reference_frame, truth_ref, reference_frame, quad
                )
                if diffuse is not None:
                    out["highlight_residual"] = highlight_residual(
                        diffuse, truth_ref, reference_frame, quad
                    )
            else:
                skip(reference_keys + ["highlight_residual"], "no reference frame")
            floor_metrics(out, skip, load_window, truth_ref, diffuse, quad)

    # the texture scores, computed beside the image-space ones (independent arrays; OpenCV and
    # numpy release the GIL: at 5 MP the two halves take ~0.6 s each), merged after them in
    # the order they were always recorded
    texture_out, texture_skipped, texture_notes = texture_part.result()
    out.update(texture_out)
    for keys, reason in texture_skipped:
        skip(keys, reason)
    notes.update(texture_notes)
    if not skipped:
        notes.pop("skipped")
    return {key: out[key] for key in METRIC_KEYS if key in out}
