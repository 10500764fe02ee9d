"""The background model of the flood-fill segmenter (:mod:`.floodfill`, steps 1-5 and 7 of its
docstring): border samples in Lab, robust outlier removal, the mean and full covariance of the
table's colour, its local (shaded) version, the Mahalanobis distance to it, and the sub-pixel
re-decision of edge pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

#: MAD -> standard deviation for normally distributed data
MAD_TO_SIGMA = 1.4826
#: least sample/background colour difference (BGR, [0, 1]) at which edges are refined
EDGE_MIN_CONTRAST = 0.04


class SegmentationError(ValueError):
    """The image cannot be segmented with these settings; ``fix`` names the parameter."""

    def __init__(self, message: str, fix: str):
        super().__init__(message)
        self.fix = fix


def border_pixels(shape: tuple[int, int], width: float) -> tuple[np.ndarray, int]:
    """Bool mask of the band along the image edge and its width in pixels.

    ``width`` < 1 is a fraction of the shorter image side, otherwise pixels (at least 1).
    """
    h, w = shape
    px = int(round(width * min(h, w))) if width < 1 else int(round(width))
    px = max(1, min(px, min(h, w) // 2))
    band = np.zeros((h, w), dtype=bool)
    band[:px] = band[-px:] = True
    band[:, :px] = band[:, -px:] = True
    return band, px


def denoise(image: np.ndarray, median_ksize: int = 3) -> np.ndarray:
    """Clip to [0, 1] and median-filter (``median_ksize`` 1 = none): removes pixel noise but,
    unlike a blur, does not move straight edges."""
    img = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
    return cv2.medianBlur(img, median_ksize) if median_ksize > 1 else img


def to_lab(image: np.ndarray, median_ksize: int = 3) -> np.ndarray:
    """BGR float [0, 1] -> float32 Lab (L 0..100) after :func:`denoise`."""
    return cv2.cvtColor(denoise(image, median_ksize), cv2.COLOR_BGR2Lab)


def robust_inliers(samples: np.ndarray, outlier_sigma: float, noise_floor: float) -> np.ndarray:
    """Bool mask of the rows of ``samples`` (N x 3) within ``outlier_sigma`` robust deviations
    (median / MAD per channel; MAD floored at ``noise_floor``) of the median in every channel."""
    centre = np.median(samples, axis=0)
    mad = np.median(np.abs(samples - centre), axis=0) * MAD_TO_SIGMA
    scale = np.maximum(mad, noise_floor)
    return np.all(np.abs(samples - centre) <= outlier_sigma * scale, axis=1)


def mahalanobis(lab: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-pixel Mahalanobis distance of ``lab`` (... x 3) to (mean, cov), float32.

    Whitened by the inverse Cholesky factor in one affine ``cv2.transform`` (a 3 x 3 matmul
    per pixel is memory-bound and numpy's is several times slower on so thin a matrix)."""
    chol = np.linalg.cholesky(np.asarray(cov, np.float64))
    whiten = np.linalg.inv(chol)
    affine = np.hstack([whiten, -(whiten @ np.asarray(mean, np.float64))[:, None]])
    shape = lab.shape[:-1]
    pixels = np.ascontiguousarray(lab, dtype=np.float32).reshape(-1, 1, 3)
    z = cv2.transform(pixels, affine.astype(np.float32))
    squared = cv2.transform(cv2.multiply(z, z), np.ones((1, 3), np.float32))
    return cv2.sqrt(squared).reshape(shape)


def masked_mean_cov(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean (3,), unbiased covariance (3, 3) and count of the ``mask`` pixels of an H x W x 3
    float32 image, without gathering them (OpenCV's masked means accumulate in float64)."""
    m8 = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    n = int(cv2.countNonZero(m8))
    if n < 2:
        return np.zeros(3), np.zeros((3, 3)), n
    mean = np.array(cv2.mean(image, m8)[:3])
    channels = cv2.split(np.ascontiguousarray(image - mean.astype(np.float32), np.float32))
    cov = np.empty((3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[i, j] = cov[j, i] = (
                cv2.mean(cv2.multiply(channels[i], channels[j]), m8)[0] * n / (n - 1)
            )
    return mean, cov, n


def _mean_cov(chosen: np.ndarray, noise_floor: float) -> tuple[np.ndarray, np.ndarray]:
    if len(chosen) < 4:
        raise SegmentationError(
            f"only {len(chosen)} border pixels look like background",
            fix="raise outlier_sigma or border_width",
        )
    chosen = chosen.astype(np.float64)
    return chosen.mean(axis=0), np.cov(chosen, rowvar=False) + np.eye(3) * noise_floor**2


def fit_background(
    samples: np.ndarray, outlier_sigma: float, noise_floor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust background colour model from border samples (N x 3 Lab): ``(mean, cov, inliers)``.

    Median/MAD rejection first (robust to a sample covering up to half the border), then one
    Mahalanobis refinement that also drops outliers the per-channel box let through.
    """
    inliers = robust_inliers(samples, outlier_sigma, noise_floor)
    mean, cov = _mean_cov(samples[inliers], noise_floor)
    inliers &= mahalanobis(samples, mean, cov) <= outlier_sigma
    mean, cov = _mean_cov(samples[inliers], noise_floor)
    return mean, cov, inliers


def smooth(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``sigma`` px; wide blurs run on a downscaled copy (the result is smooth
    anyway), which keeps a 50 px blur of a 1280 x 960 image to a few milliseconds."""
    factor = int(sigma // 4)
    if factor < 2:
        return cv2.GaussianBlur(image, (0, 0), sigma)
    h, w = image.shape[:2]
    small = cv2.resize(image, (-(-w // factor), -(-h // factor)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / factor)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def local_background(
    lab: np.ndarray, background: np.ndarray, sigma: float, fallback: np.ndarray
) -> np.ndarray:
    """Smooth per-pixel background colour: a Gaussian-weighted mean (``sigma`` px) of the
    background pixels only (normalised convolution), so it follows slow shading of the table and
    is never pulled towards the sample; far from any background it tends to ``fallback``."""
    weight = background.astype(np.float32)
    eps = np.float32(1e-3)
    num = smooth(lab * weight[..., None], sigma)
    den = smooth(weight, sigma)
    # (num + eps * fallback) / (den + eps), in place: at 5 MP each colour temporary is 60 MB
    num += eps * fallback.astype(np.float32)
    den += eps
    num /= den[..., None]
    return num


def _normalised_blur(
    image: np.ndarray, weight: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    w = weight.astype(np.float32)
    num = cv2.GaussianBlur(image * w[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(w, (0, 0), sigma)
    return num / np.maximum(den, 1e-6)[..., None], den


def refine_edges(
    image: np.ndarray, mask: np.ndarray, valid: np.ndarray, sigma: float = 3.0
) -> np.ndarray:
    """Move the mask boundary to where each edge pixel is at least half sample.

    The flood fill's threshold sits close to the background colour, so every anti-aliased edge
    pixel with a little sample in it becomes sample: the mask is about half a pixel too large
    all round. Each pixel within 1 px of the boundary is a blend ``alpha * s + (1 - alpha) * b``
    of the local sample colour ``s`` (mean of the mask eroded by 2 px, Gaussian ``sigma``) and
    the local background ``b`` (same, outside the mask dilated by 2 px); it is kept as sample
    iff its projection gives ``alpha >= 0.5``. Done on the BGR values, where blending is linear,
    and only where ``s`` and ``b`` differ by at least EDGE_MIN_CONTRAST.
    """
    m8 = mask.astype(np.uint8)
    band = (cv2.dilate(m8, _disk(1)) ^ cv2.erode(m8, _disk(1))).astype(bool) & valid
    out = mask.copy()
    ys, xs = np.nonzero(band)
    if len(ys) == 0:
        return out
    # Only the band is decided: work in its bounding box grown by the blur's reach (OpenCV's
    # float Gaussian kernel radius is 4 sigma) plus the 2 px erosion, which gives the same
    # numbers as the whole image.
    reach = int(np.ceil(4 * sigma)) + 4
    h, w = mask.shape
    y0, y1 = max(0, ys.min() - reach), min(h, ys.max() + reach + 1)
    x0, x1 = max(0, xs.min() - reach), min(w, xs.max() + reach + 1)
    box = (slice(y0, y1), slice(x0, x1))
    m8, valid_box, image = m8[box], valid[box], np.asarray(image[box], np.float32)
    inner = cv2.erode(m8, _disk(2)).astype(bool) & valid_box
    outer = ~cv2.dilate(m8, _disk(2)).astype(bool) & valid_box
    sample, w_sample = _normalised_blur(image, inner, sigma)
    backgr, w_backgr = _normalised_blur(image, outer, sigma)
    by, bx = ys - y0, xs - x0
    s_px, b_px, i_px = sample[by, bx], backgr[by, bx], image[by, bx]
    d = s_px - b_px
    contrast2 = (d * d).sum(axis=1)
    alpha = ((i_px - b_px) * d).sum(axis=1) / np.maximum(contrast2, 1e-12)
    decide = (
        (w_sample[by, bx] > 0.05) & (w_backgr[by, bx] > 0.05) & (contrast2 >= EDGE_MIN_CONTRAST**2)
    )
    out[ys[decide], xs[decide]] = alpha[decide] >= 0.5
    return out


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _components_touching(region: np.ndarray, seeds: np.ndarray, connectivity: int) -> np.ndarray:
    """The parts of ``region`` connected to any True pixel of ``seeds & region``."""
    n, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=connectivity)
    hit = np.zeros(n, dtype=bool)
    hit[np.unique(labels[seeds & region])] = True
    hit[0] = False  # label 0 is outside the region
    return hit[labels]


def drop_foreign(
    lab: np.ndarray, mask: np.ndarray, tolerance: float, noise_floor: float, radius: int
) -> tuple[np.ndarray, int]:
    """Cut off parts of the mask that have neither the background's colour nor the sample's.

    The flood fill makes sample of everything unlike the table, so dark marks printed on a base
    plate that touch the sample join its component. The sample's own colour model (mean and
    covariance of the mask's core: eroded by a twentieth of its inscribed size) tells them
    apart: pixels farther than ``tolerance`` from it, in blobs wider than an opening of
    ``radius`` (so the 1 px blended edge and pixel noise are not touched), are removed, and the
    part still connected to the core is kept. Sample pixels of an unusual colour inside the
    sample come back as enclosed holes; the caller fills those. Returns (mask, pixels removed).
    """
    m8 = mask.astype(np.uint8)
    inscribed = float(cv2.distanceTransform(m8, cv2.DIST_L2, 3).max())
    core = cv2.erode(m8, _disk(max(2, int(inscribed / 20)))).astype(bool)
    if core.sum() < 16:
        return mask, 0
    samples = lab[core][:: max(1, int(core.sum()) // 50000)]
    mean, cov, _ = fit_background(samples, 3.0, noise_floor)
    far = (mahalanobis(lab, mean, cov) > tolerance) & mask
    if radius > 0:
        far = cv2.morphologyEx(far.astype(np.uint8), cv2.MORPH_OPEN, _disk(radius)).astype(bool)
    if not far.any():
        return mask, 0
    rest = (mask & ~far).astype(np.uint8)
    if radius > 0:
        rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, _disk(2 * radius))
    kept = _components_touching(rest.astype(bool), core & ~far, connectivity=8)
    return kept, int(mask.sum() - kept.sum())
