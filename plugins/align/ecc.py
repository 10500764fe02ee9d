"""Sub-pixel alignment: ``aligner.refine_ecc`` refines every homography against the reference by
ECC on the sample.

Why: the per-pixel minimum is unforgiving. A homography 0.5 px off puts a dark texel of one frame
on a bright texel of the reference along every edge, and the minimum keeps it: dark seams
(docs/plugins.md gives the measurements). SIFT keypoints on a working-size image and a RANSAC
fit to them are typically a fraction of a pixel to a few pixels off; on a repetitive texture
(tiles, a checker) whole homographies are one period off.

``aligner.refine_ecc`` (:func:`refine_ecc_pyramid`): maximise the enhanced correlation
coefficient (``cv2.findTransformECCWithMask``, homography motion) between the high-passed grey
frame and reference, coarse to fine over an image pyramid (each level's result seeds the next),
on the *sample* only: the reference's flood-fill segmentation (the homography is that of the
sample's plane, and a table below it or a background at another depth would pull the fit), with
saturated pixels masked in both images.

A refinement must not make an alignment worse (``guard``, on by default). ECC over a pyramid can
converge elsewhere than it started: a coarse level locks onto glare or a shading gradient, the
finer levels then hold a wrong optimum (a periodic texture one period off, a flat region where
nothing pins the fit). So a refined homography is accepted only if (a) the agreement ECC
optimises, measured at full resolution the same way for both (:func:`ecc_agreement`), is not
lower than the unrefined homography's, and (b) it stays with the features: the median
reprojection error of the matcher's RANSAC inliers (carried in ``Alignment.inliers``) under it is
at most ``max(1.5 x, +1 px)`` theirs under the feature homography (:func:`feature_error`).
Otherwise, and when ECC fails, leaves the plane (:func:`~difftex.geometry.homography_defect`),
jumps further than ``max_shift_px`` or leaves a residual above ``max_residual_px`` that the
unrefined homography does not, the frame keeps its feature homography and
``Alignment.info[i]["refine_status"]`` says why (``rejected: lowers agreement``, ``rejected:
moves away from features``, ...): the refinement never drops a frame the matcher kept, but
one whose homography nothing but the orientation prior supports (``info[i]["support"]``,
:data:`~difftex.artifacts.PRIOR_ONLY`) and on which ECC does not converge at all: nothing
confirms it (:func:`refine_frame`). With ``guard: false`` those frames are dropped with their
reason instead (the unguarded behaviour).

The residual misalignment is measured independently of ECC (:func:`residual_misalignment`):
the warped frame and the reference are cut into tiles over the sample, each tile's shift is
measured by phase correlation (sub-pixel), and the median and 90th percentile of the shift
lengths, in reference pixels, go to ``Alignment.info[i]`` (``residual_px``,
``residual_max_px``), with the ECC correlation and the refinement's own shift.
"""

from __future__ import annotations

import hashlib
import math
import re
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import cv2
import numpy as np

from difftex.artifacts import PRIOR_ONLY, Alignment
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import homography_defect, project_points, resize_transform, warp_to_reference
from difftex.imaging import SATURATED, as_grey, high_pass
from difftex.parallel import opencv_single_threaded, worker_count
from difftex.params import Param
from difftex.stage import Stage, StageContext

from ..segment.floodfill import SegmentationError, segment_floodfill
from .matcher_params import MAX_SCALE

#: ECC's finest level is the largest halving of the images whose long side is at most this:
#: ECC costs in proportion to the pixels, and at 2048 px its sub-pixel precision (a few
#: hundredths of a pixel there) is still about 0.1 px of a 5 MP frame
ECC_MAX_SIDE = 2048


def finest_level(width: int, height: int, max_side: int | None = None) -> int:
    """The pyramid level ECC stops at: the least k with ``max(width, height) / 2^k`` at most
    ``max_side`` (None: :data:`ECC_MAX_SIDE`)."""
    limit = ECC_MAX_SIDE if max_side is None else max_side
    k = 0
    while max(width, height) / 2**k > limit:
        k += 1
    return k


def pyramid_levels(width: int, height: int, levels: int, coarsest: int = 64) -> int:
    """How many levels to use: at most ``levels``, the coarsest short side at least
    ``coarsest`` pixels."""
    n = 1
    while n < levels and min(width, height) / 2**n >= coarsest:
        n += 1
    return n


#: reference segmentations kept by content (the refinement and the compositor both ask)
_SEGMENTATIONS: OrderedDict = OrderedDict()
_SEGMENTATIONS_KEPT = 2
_SEGMENTATIONS_LOCK = threading.Lock()


def reference_segmentation(reference: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """``(mask, None)``: the flood-fill segmentation of ``reference``, or ``(None, why)`` when
    it fails; a fresh copy of a result kept by the image's content (its digest, shape and
    type), so a second stage of the same run does not segment the same frame again (at 5 MP
    2.3 s each; hashing the image is 1/40 of it)."""
    image = np.ascontiguousarray(reference)
    key = (
        hashlib.blake2b(image.data, digest_size=16).hexdigest(),
        image.shape,
        image.dtype.str,
    )
    with _SEGMENTATIONS_LOCK:
        kept = _SEGMENTATIONS.get(key)
    if kept is None:
        try:
            kept = (segment_floodfill(reference).mask, None)
        except SegmentationError as exc:
            kept = (None, str(exc))
        with _SEGMENTATIONS_LOCK:
            _SEGMENTATIONS[key] = kept
            while len(_SEGMENTATIONS) > _SEGMENTATIONS_KEPT:
                _SEGMENTATIONS.popitem(last=False)
    mask, failure = kept
    return (None if mask is None else mask.copy()), failure


def sample_region(reference: np.ndarray, margin_px: int = 8) -> tuple[np.ndarray, str]:
    """Bool mask of the sample in the reference frame (flood-fill segmentation of the frame
    itself, highlights and all), dilated by ``margin_px`` (negative: eroded), and how it was
    found; the whole image when segmentation fails or finds less than 2 % of it."""
    h, w = reference.shape[:2]
    mask, failure = reference_segmentation(reference)
    if mask is None:
        return np.ones((h, w), bool), f"whole image (segmentation failed: {failure})"
    if mask.mean() < 0.02:
        return np.ones((h, w), bool), "whole image (segmentation found too little)"
    if margin_px:
        r = abs(int(margin_px))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        op = cv2.dilate if margin_px > 0 else cv2.erode
        mask = op(mask.astype(np.uint8), kernel).astype(bool)
    return mask, "sample (flood fill of the reference)"


def ecc_threads(frames: int) -> int:
    """Threads that refine frames at once: one per CPU core (``os.cpu_count``), at most
    ``frames``, at least 1 (:func:`difftex.parallel.worker_count`)."""
    return worker_count(frames)


# --------------------------------------------------------------------------- ECC


class EccFailure(Exception):
    """The ECC refinement did not converge (the reason is the message)."""


def refine_ecc_pyramid(
    frame: np.ndarray,
    reference: np.ndarray,
    H: np.ndarray,
    region: np.ndarray | None = None,
    *,
    levels: int = 3,
    iterations: int = 60,
    eps: float = 1e-6,
    hp_sigma: float = 3.0,
    gauss_size: int = 3,
    max_side: int | None = None,
) -> tuple[np.ndarray, float]:
    """Reference function: ``H`` (frame -> reference) refined by ECC on a pyramid.

    ``frame``, ``reference``: BGR float (or grey) images; ``region``: bool mask of reference
    pixels to align on (None: all). At each level (coarse to fine, factor 2) both images are
    reduced (``INTER_AREA``), grey, high-passed (``hp_sigma`` px of that level), saturated
    pixels masked, and ``cv2.findTransformECCWithMask`` (homography motion) refines the
    homography conjugated to that level. Returns ``(H_refined, correlation)`` at full
    resolution; raises :class:`EccFailure` if a level does not converge. ``max_side``: the
    finest level is the largest halving whose long side is at most this (None:
    :data:`ECC_MAX_SIDE`); ``levels`` are counted from there.
    """
    ref_g, img_g = as_grey(reference), as_grey(frame)
    rh, rw = ref_g.shape
    finest = finest_level(rw, rh, max_side)
    n = pyramid_levels(rw // 2**finest, rh // 2**finest, levels) + finest
    H = np.asarray(H, np.float64) / H[2, 2]
    opts = (iterations, eps, hp_sigma, gauss_size, finest)
    if region is None:
        return _ecc_levels(img_g, ref_g, H, np.ones((rh, rw), bool), n, *opts)
    region = np.asarray(region, bool)
    boxes = ecc_crop_boxes(region, H, img_g.shape[::-1], 2 ** (n - 1), hp_sigma)
    if boxes is None:
        return _ecc_levels(img_g, ref_g, H, region, n, *opts)
    (rx0, ry0, rx1, ry1), (fx0, fy0, fx1, fy1) = boxes
    T_r = np.array([[1.0, 0, -rx0], [0, 1.0, -ry0], [0, 0, 1.0]])
    T_f = np.array([[1.0, 0, -fx0], [0, 1.0, -fy0], [0, 0, 1.0]])
    H_crop, correlation = _ecc_levels(
        img_g[fy0:fy1, fx0:fx1],
        ref_g[ry0:ry1, rx0:rx1],
        T_r @ H @ np.linalg.inv(T_f),
        region[ry0:ry1, rx0:rx1],
        n,
        *opts,
    )
    H = np.linalg.inv(T_r) @ H_crop @ T_f
    return H / H[2, 2], correlation


#: ECC runs on the region's bounding box when that box (and the frame's part that maps onto it)
#: is at most this fraction of the images' area
CROP_MAX_AREA = 0.8
#: the crop's margin around the region: this many high-pass sd of the coarsest level (the
#: high pass and ECC's own Gaussian then see the same neighbourhood as on the whole image)
CROP_MARGIN_SD = 4.0
#: and, in the frame, this many pixels more for the refinement's own shift
CROP_SHIFT_PX = 16


def ecc_crop_boxes(
    region: np.ndarray, H: np.ndarray, frame_size: tuple[int, int], step: int, hp_sigma: float
):
    """``((x0, y0, x1, y1) in the reference, (x0, y0, x1, y1) in the frame)``: the boxes ECC
    needs of both images to align ``region`` (bool, reference pixels) under ``H`` (frame ->
    reference), or None when they would save little (each more than ``CROP_MAX_AREA`` of its
    image) or the region is empty.

    Why: ``cv2.findTransformECC`` costs in proportion to the template's pixels and the input's,
    masked or not; the sample is often a third of the frame. The boxes start on multiples of
    ``step`` (the coarsest level's factor), so every pyramid level's pixels are those of the
    whole image's; the margin covers the high pass at the coarsest level. What ECC sees of the
    region is then the same as on the whole images (up to the Gaussians' border rounding)."""
    rh, rw = region.shape
    fw, fh = frame_size
    ys, xs = np.nonzero(region)
    if xs.size == 0:
        return None
    margin = int(math.ceil(CROP_MARGIN_SD * hp_sigma * step))

    def box(x0, y0, x1, y1, width, height, extra):
        x0 = max(0, int(math.floor(x0)) - margin - extra) // step * step
        y0 = max(0, int(math.floor(y0)) - margin - extra) // step * step
        x1 = min(width, -(-(int(math.ceil(x1)) + 1 + margin + extra) // step) * step)
        y1 = min(height, -(-(int(math.ceil(y1)) + 1 + margin + extra) // step) * step)
        return x0, y0, x1, y1

    ref_box = box(xs.min(), ys.min(), xs.max(), ys.max(), rw, rh, 0)
    x0, y0, x1, y1 = ref_box
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
    try:
        G = np.linalg.inv(np.asarray(H, np.float64))
    except np.linalg.LinAlgError:
        return None
    q = np.c_[corners, np.ones(4)] @ G.T
    if np.any(q[:, 2] <= 1e-9):  # the box reaches the horizon of the frame's plane
        return None
    q = q[:, :2] / q[:, 2:]
    if not np.all(np.isfinite(q)):
        return None
    frame_box = box(
        q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max(), fw, fh, CROP_SHIFT_PX
    )
    fx0, fy0, fx1, fy1 = frame_box
    if fx1 - fx0 < 16 or fy1 - fy0 < 16:
        return None
    ref_share = (x1 - x0) * (y1 - y0) / (rw * rh)
    frame_share = (fx1 - fx0) * (fy1 - fy0) / (fw * fh)
    if ref_share > CROP_MAX_AREA and frame_share > CROP_MAX_AREA:
        return None
    return ref_box, frame_box


def crop_to_region(
    frame: np.ndarray,
    reference: np.ndarray,
    region: np.ndarray,
    homographies: list[np.ndarray],
    filter_sd: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """``(frame, reference, region, homographies)`` cut to what a measurement over ``region``
    reads: the region's bounding box in the reference and the part of the frame that maps onto
    it (:func:`ecc_crop_boxes` for the first homography, with the margin of Gaussians of up
    to ``filter_sd`` px), the homographies conjugated to the crops; the inputs unchanged when
    the crop would save little.

    Why: the refinement's guard and its residual measurement warp and filter the whole frame
    once or twice per frame, though they look at the sample only (at 5 MP 0.6-0.9 s a frame,
    more than ECC itself). The homographies compared differ by a few pixels at most (the
    refinement's shift is bounded), inside the frame box's own margin."""
    boxes = ecc_crop_boxes(region, homographies[0], frame.shape[1::-1], 1, filter_sd)
    if boxes is None:
        return frame, reference, region, list(homographies)
    (rx0, ry0, rx1, ry1), (fx0, fy0, fx1, fy1) = boxes
    T_r = np.array([[1.0, 0, -rx0], [0, 1.0, -ry0], [0, 0, 1.0]])
    F_inv = np.array([[1.0, 0, fx0], [0, 1.0, fy0], [0, 0, 1.0]])
    return (
        frame[fy0:fy1, fx0:fx1],
        reference[ry0:ry1, rx0:rx1],
        np.asarray(region, bool)[ry0:ry1, rx0:rx1],
        [T_r @ np.asarray(H, np.float64) @ F_inv for H in homographies],
    )


def _ecc_levels(img_g, ref_g, H, region, n, iterations, eps, hp_sigma, gauss_size, finest=0):
    """:func:`refine_ecc_pyramid`'s levels on grey images (levels ``n - 1`` down to
    ``finest``, coarse to fine; level l is reduced 2^l)."""
    rh, rw = ref_g.shape
    fh, fw = img_g.shape
    correlation = float("nan")
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, eps)
    for level in reversed(range(finest, n)):
        s = 2**level
        rsize = (max(8, round(rw / s)), max(8, round(rh / s)))
        fsize = (max(8, round(fw / s)), max(8, round(fh / s)))
        S_r = resize_transform((rw, rh), rsize)
        S_f = resize_transform((fw, fh), fsize)
        r_img = cv2.resize(ref_g, rsize, interpolation=cv2.INTER_AREA) if s > 1 else ref_g
        f_img = cv2.resize(img_g, fsize, interpolation=cv2.INTER_AREA) if s > 1 else img_g
        r_mask = (
            region
            if s == 1
            else cv2.resize(region.astype(np.float32), rsize, interpolation=cv2.INTER_AREA) > 0.5
        )
        r_mask = (r_mask & (r_img < SATURATED)).astype(np.uint8)
        f_mask = (f_img < SATURATED).astype(np.uint8)
        if r_mask.sum() < 64:
            raise EccFailure(f"too few region pixels at pyramid level {level}")
        H_l = S_r @ H @ np.linalg.inv(S_f)
        warp = np.linalg.inv(H_l)
        warp = (warp / warp[2, 2]).astype(np.float32)
        try:
            correlation, warp = cv2.findTransformECCWithMask(
                high_pass(r_img, hp_sigma),
                high_pass(f_img, hp_sigma),
                r_mask,
                f_mask,
                warp,
                cv2.MOTION_HOMOGRAPHY,
                criteria,
                gauss_size,
            )
        except cv2.error as exc:
            text = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
            # OpenCV's own words, "error: (-7:Iterations do not converge) ...", without its path
            short = re.search(r"error: \(-?\d+:([^)]*)\)", text)
            text = short.group(1).strip() if short else text[:120]
            raise EccFailure(f"ECC did not converge at pyramid level {level}: {text}") from None
        if not np.all(np.isfinite(warp)) or abs(np.linalg.det(warp)) < 1e-12:
            raise EccFailure(f"ECC diverged at pyramid level {level}")
        H_l = np.linalg.inv(warp.astype(np.float64))
        H = np.linalg.inv(S_r) @ H_l @ S_f
        H = H / H[2, 2]
    return H, float(correlation)


def ecc_agreement(
    frame: np.ndarray,
    reference: np.ndarray,
    homographies: list[np.ndarray],
    region: np.ndarray | None = None,
    *,
    hp_sigma: float = 3.0,
    gauss_size: int = 3,
) -> list[float]:
    """Reference function: the correlation ECC maximises, at full resolution, for each of
    ``homographies`` (frame -> reference), over one common set of pixels.

    As :func:`refine_ecc_pyramid` prepares its finest level: grey, high-passed (``hp_sigma``),
    smoothed by ``cv2.findTransformECC``'s ``gauss_size`` Gaussian; the frame is warped onto the
    reference by each homography. The pixels compared are those of ``region`` unclipped in the
    reference and, under *every* homography, covered and unclipped in the warped frame, so the
    values differ only by the homographies. Each value is the zero-mean normalised correlation
    there (NaN when fewer than 64 pixels are common or an image is flat).
    """
    ref_g, img_g = as_grey(reference), as_grey(frame)
    if region is not None:  # only the region's box is compared (the same pixels, less work)
        img_g, ref_g, region, homographies = crop_to_region(
            img_g, ref_g, region, homographies, hp_sigma + gauss_size
        )
    h, w = ref_g.shape
    common = np.ones((h, w), bool) if region is None else np.asarray(region, bool).copy()
    common &= ref_g < SATURATED
    k = (gauss_size, gauss_size)
    ref_t = cv2.GaussianBlur(high_pass(ref_g, hp_sigma), k, 0)
    img_t = cv2.GaussianBlur(high_pass(img_g, hp_sigma), k, 0)
    clipped = (img_g >= SATURATED).astype(np.float32)
    warped = []
    for H in homographies:
        texture, valid = warp_to_reference(img_t, H, (w, h))
        glare, _ = warp_to_reference(clipped, H, (w, h))
        common &= valid & (glare < 0.5)
        warped.append(texture)
    if common.sum() < 64:
        return [float("nan")] * len(homographies)
    r = ref_t[common].astype(np.float64)
    r -= r.mean()
    rr = float(np.dot(r, r))
    out = []
    for texture in warped:
        t = texture[common].astype(np.float64)
        t -= t.mean()
        denom = math.sqrt(rr * float(np.dot(t, t)))
        out.append(float(np.dot(r, t) / denom) if denom > 1e-12 else float("nan"))
    return out


def feature_error(H: np.ndarray, points: np.ndarray) -> float:
    """Median distance (reference px) between where ``H`` sends the frame side of ``points``
    ((K, 4) rows: frame x, y, reference x, y, as ``Alignment.inliers`` carries them) and their
    reference side."""
    pts = np.asarray(points, np.float64).reshape(-1, 4)
    return float(np.median(np.linalg.norm(project_points(H, pts[:, :2]) - pts[:, 2:], axis=1)))


def guard_refinement(
    frame: np.ndarray,
    reference: np.ndarray,
    H0: np.ndarray,
    H: np.ndarray,
    region: np.ndarray,
    points: np.ndarray | None,
    hp_sigma: float,
    entry: dict,
) -> str | None:
    """Why the refined ``H`` must not replace ``H0`` (None: it may): it lowers the agreement
    ECC optimises (:func:`ecc_agreement`), or it moves away from the feature inliers
    ``points`` (median error above ``max(1.5 x, 1 px more than)`` theirs under ``H0``; not
    checked without points). The figures go into ``entry``."""
    before, after = ecc_agreement(frame, reference, [H0, H], region, hp_sigma=hp_sigma)
    entry["agreement_unrefined"] = round(before, 5) if math.isfinite(before) else None
    entry["agreement_refined"] = round(after, 5) if math.isfinite(after) else None
    why = None
    if math.isfinite(before) and not (math.isfinite(after) and after >= before):
        why = "lowers agreement"
    if points is not None and len(points) >= 4:
        e0, e1 = feature_error(H0, points), feature_error(H, points)
        entry["feature_error_px_unrefined"] = round(e0, 4)
        entry["feature_error_px_refined"] = round(e1, 4)
        if why is None and e1 > max(1.5 * e0, e0 + 1.0):
            why = "moves away from features"
    return why


def _cell_shift(
    ref: np.ndarray, img: np.ndarray, use: np.ndarray, iterations: int, min_eigen: float
) -> np.ndarray | None:
    """Lucas-Kanade translation (dx, dy) that moves ``img`` onto ``ref`` over ``use``, or None
    if the cell's gradients do not fix both directions (the aperture problem: a cell that only
    holds lines of one direction)."""
    gy, gx = np.gradient(ref)
    gx, gy = gx[use], gy[use]
    A = np.array([[np.dot(gx, gx), np.dot(gx, gy)], [np.dot(gx, gy), np.dot(gy, gy)]])
    if np.linalg.eigvalsh(A / use.sum())[0] < min_eigen:
        return None
    r = ref[use]
    r = r - r.mean()
    d = np.zeros(2)
    h, w = ref.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(iterations):
        moved = cv2.remap(
            img,
            xs + np.float32(d[0]),
            ys + np.float32(d[1]),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )[use]
        moved = moved - moved.mean()
        scale = math.sqrt(float(np.dot(r, r)) / max(float(np.dot(moved, moved)), 1e-12))
        e = moved * scale - r
        step = -np.linalg.solve(A, np.array([np.dot(gx, e), np.dot(gy, e)]))
        d = d + step
        if np.hypot(*step) < 1e-3 or np.hypot(*d) > 4:
            break
    return d


def residual_misalignment(
    frame: np.ndarray,
    reference: np.ndarray,
    H: np.ndarray,
    region: np.ndarray | None = None,
    *,
    grid: int = 3,
    smooth_sigma: float = 1.0,
    hp_sigma: float = 4.0,
    iterations: int = 4,
    min_eigen: float = 1e-6,
) -> dict:
    """Reference function: how far the warped frame still is from the reference, in pixels.

    The frame is warped by ``H``; both images are grey, band-passed (a Gaussian of
    ``smooth_sigma`` px minus one of ``hp_sigma``: noise and smooth glare out), and the
    bounding box of ``region`` is cut into ``grid`` x ``grid`` cells. In each cell, over the
    region's unclipped pixels the warped frame covers, a Lucas-Kanade translation (iterated,
    normalised for contrast, so it is independent of ECC's homography fit) measures the local
    displacement; a cell whose gradients do not fix both directions is skipped. Returns
    ``{"residual_px": mean displacement length over the cells, "residual_max_px": the largest,
    "residual_cells": cells measured}`` (None values when no cell qualifies). A homography that
    is right leaves only noise, a few hundredths of a pixel; one that is off, or a surface that
    is not the plane, shows as displacement in some cells.
    """
    ref_g, img_g = as_grey(reference), as_grey(frame)
    if region is not None:  # only the region's box is measured (the same cells, less work)
        img_g, ref_g, region, (H,) = crop_to_region(img_g, ref_g, region, [H], hp_sigma + 1)
    h, w = ref_g.shape
    region = np.ones((h, w), bool) if region is None else np.asarray(region, bool)
    warped, valid = warp_to_reference(img_g, H, (w, h))
    ok = region & valid & (ref_g < SATURATED) & (warped < SATURATED)

    def band(image):
        return (
            cv2.GaussianBlur(image, (0, 0), smooth_sigma)
            - cv2.GaussianBlur(image, (0, 0), hp_sigma)
        ).astype(np.float32)

    ref_b, img_b = band(ref_g), band(warped)
    ok = cv2.erode(ok.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    empty = {"residual_px": None, "residual_max_px": None, "residual_cells": 0}
    if ok.sum() < 100:
        return empty
    ys, xs = np.nonzero(ok)
    x_edges = np.linspace(xs.min(), xs.max() + 1, grid + 1).astype(int)
    y_edges = np.linspace(ys.min(), ys.max() + 1, grid + 1).astype(int)
    lengths = []
    for y0, y1 in zip(y_edges[:-1], y_edges[1:]):
        for x0, x1 in zip(x_edges[:-1], x_edges[1:]):
            use = ok[y0:y1, x0:x1]
            if use.sum() < 50:
                continue
            d = _cell_shift(ref_b[y0:y1, x0:x1], img_b[y0:y1, x0:x1], use, iterations, min_eigen)
            if d is not None:
                lengths.append(float(np.hypot(*d)))
    if not lengths:
        return empty
    return {
        "residual_px": round(float(np.mean(lengths)), 4),
        "residual_max_px": round(float(np.max(lengths)), 4),
        "residual_cells": len(lengths),
    }


def region_shift(H_a: np.ndarray, H_b: np.ndarray, region: np.ndarray) -> float:
    """Largest distance (reference px) between where ``H_a`` and ``H_b`` put the frame points
    that land on the corners of ``region``'s bounding box."""
    ys, xs = np.nonzero(region)
    box = np.array(
        [[xs.min(), ys.min()], [xs.max(), ys.min()], [xs.max(), ys.max()], [xs.min(), ys.max()]],
        np.float64,
    )
    frame_pts = project_points(np.linalg.inv(H_a), box)
    return float(np.max(np.linalg.norm(project_points(H_b, frame_pts) - box, axis=1)))


@dataclass(frozen=True)
class EccConfig:
    """The params of ``aligner.refine_ecc``: how :func:`refine_frame` refines and judges."""

    levels: int = 3
    iterations: int = 60
    eps: float = 1e-6
    hp_sigma: float = 3.0
    region: str = "sample"
    margin_px: int = 8
    max_shift_px: float = 6.0
    max_residual_px: float | None = 1.0
    max_scale: float = 8.0
    guard: bool = True

    @classmethod
    def from_params(cls, p: dict) -> EccConfig:
        return cls(**{f.name: p[f.name] for f in fields(cls)})

    def region_of(self, reference: np.ndarray) -> tuple[np.ndarray, str]:
        """The reference pixels aligned on, and how they were found."""
        if self.region == "sample":
            return sample_region(reference, self.margin_px)
        return np.ones(reference.shape[:2], bool), "whole image"


def refine_frame(
    image: np.ndarray,
    reference: np.ndarray,
    H0: np.ndarray,
    region: np.ndarray,
    width: int,
    height: int,
    config: EccConfig,
    entry: dict,
    points: np.ndarray | None = None,
) -> tuple[str | None, np.ndarray | None]:
    """One frame of ``aligner.refine_ecc``: ``(reason it is dropped or None, its H or None)``;
    the correlation, shift, residual and the guard's figures go into ``entry``.

    Guarded (``config.guard``): a refinement that fails, leaves the plane (when ``H0`` was on
    it), moves the sample beyond ``max_shift_px``, fails :func:`guard_refinement` against the
    feature inliers ``points``, or leaves a residual above ``max_residual_px`` larger than
    ``H0``'s is rejected: the frame keeps ``H0`` and ``entry["refine_status"]`` says why.
    Except for an ``H0`` nothing but the orientation prior supports (``entry["support"]`` is
    :data:`~difftex.artifacts.PRIOR_ONLY`): when ECC does not converge on it at all, the frame
    is dropped, as nothing confirms it (a repeated texture: the correlation with the prior can
    lock one tile period off and still score NCC 0.98; measured on metal_16bit, frame 27,
    55 px off, whose ECC fails; every right prior-only frame of the nine standard scenes and
    the six quick train seeds converged).
    A jump beyond ``max_shift_px`` keeps ``H0`` as for any frame: on varnished wood in sun
    every prior-only frame jumps, and dropping them left no frame. Unguarded: such frames are
    dropped (no H, or the refined H when only the residual is too large)."""
    unsupported = entry.get("support") == PRIOR_ONLY

    def reject(why: str, H_dropped: np.ndarray | None = None, confirms: bool = True):
        if not config.guard:
            return why, H_dropped
        if unsupported and not confirms:
            entry["refined"] = False
            entry["refine_status"] = f"dropped: {why}, and only the orientation prior supports it"
            return (
                f"{why}; nothing but the orientation prior supports its homography "
                f"(a repeated texture can match one period off)",
                None,
            )
        entry["refined"] = False
        entry["refine_status"] = f"rejected: {why}"
        entry.update(residual_misalignment(image, reference, H0, region))
        return None, np.asarray(H0, np.float64)

    try:
        H, corr = refine_ecc_pyramid(
            image,
            reference,
            H0,
            region,
            levels=config.levels,
            iterations=config.iterations,
            eps=config.eps,
            hp_sigma=config.hp_sigma,
        )
    except EccFailure as exc:
        return reject(f"ECC refinement failed: {exc}", confirms=False)
    entry["ecc_correlation"] = round(corr, 5)
    defect = homography_defect(H, width, height, max_scale=config.max_scale)
    if (
        defect is not None
        and homography_defect(H0, width, height, max_scale=config.max_scale) is None
    ):
        return reject(f"ECC refinement left the plane: {defect}")
    shift = region_shift(H0, H, region)
    entry["refine_shift_px"] = round(shift, 4)
    if shift > config.max_shift_px:
        return reject(
            f"ECC refinement moved the sample {shift:.1f} px (max_shift_px "
            f"{config.max_shift_px:g}): it converged elsewhere"
        )
    if config.guard:
        why = guard_refinement(image, reference, H0, H, region, points, config.hp_sigma, entry)
        if why is not None:
            return reject(why)
    entry.update(residual_misalignment(image, reference, H, region))
    limit = config.max_residual_px
    residual = entry.get("residual_px")
    if limit is not None and residual is not None and residual > limit:
        why = f"residual misalignment {residual:.2f} px after ECC above max_residual_px {limit:g}"
        if not config.guard:
            entry["refined"] = True
            return why, H
        unrefined = residual_misalignment(image, reference, H0, region).get("residual_px")
        if unrefined is not None and unrefined < residual:
            return reject(why)
    entry["refined"] = True
    if config.guard:
        entry["refine_status"] = "accepted"
    return None, H


def ecc_record(
    region: np.ndarray,
    how: str,
    kept: list,
    todo: list,
    dropped: dict,
    dropped_before: dict,
    residuals: dict,
    statuses: dict | None = None,
) -> dict:
    """The run record of ``aligner.refine_ecc``; ``statuses``: the guard's verdict by frame."""
    statuses = statuses or {}
    measured = [v for v in residuals.values() if v is not None]
    return dict(
        region=how,
        region_fraction=round(float(region.mean()), 4),
        refined=len(kept),
        dropped_here=len([i for i in todo if i in dropped and i not in dropped_before]),
        residual_px={str(i): v for i, v in sorted(residuals.items())},
        residual_px_median=float(np.median(measured)) if measured else None,
        rejected={
            str(i): status
            for i, status in sorted(statuses.items())
            if status.startswith("rejected")
        },
    )


class EccRefiner(Stage):
    """Refine every aligned frame's homography by pyramid ECC on the sample; drop failures."""

    name = "aligner.refine_ecc"
    summary = "refine each homography against the reference by pyramid ECC on the sample"
    inputs = {"capture": Capture, "alignment": Alignment}
    outputs = {"alignment": Alignment}
    params = (
        Param(
            "levels",
            "int",
            3,
            "pyramid levels (factor 2; fewer if the image is small)",
            minimum=1,
            maximum=10,
        ),
        Param("iterations", "int", 60, "ECC iterations per level", minimum=1, maximum=500),
        Param(
            "eps",
            "float",
            1e-6,
            "ECC convergence threshold (correlation increment)",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "hp_sigma",
            "float",
            3.0,
            "high-pass Gaussian sd (px of each level)",
            minimum=0.5,
            maximum=32.0,
        ),
        Param(
            "region",
            "str",
            "sample",
            "pixels aligned on: sample (flood fill of the reference, see margin_px) or all",
            choices=("sample", "all"),
        ),
        Param(
            "margin_px",
            "int",
            8,
            "grow (shrink if negative) the sample region by this (its "
            "outline then takes part: it fixes the position where the texture is weak)",
            minimum=-50,
            maximum=50,
        ),
        Param(
            "max_shift_px",
            "float",
            6.0,
            "drop a frame whose refinement moves the sample's "
            "corners further than this (it converged elsewhere)",
            minimum=0.0,
            maximum=1000.0,
        ),
        Param(
            "max_residual_px",
            "float",
            1.0,
            "drop a frame whose measured residual "
            "misalignment (median tile shift) exceeds this (null: keep)",
            minimum=0.0,
            maximum=100.0,
            nullable=True,
        ),
        Param(
            "max_scale",
            "float",
            8.0,
            "plane-plausibility limit of homography_defect",
            minimum=1.0,
            maximum=MAX_SCALE,
        ),
        Param(
            "guard",
            "bool",
            True,
            "accept a refinement only if it does not lower ECC's agreement at full resolution "
            "and stays with the feature inliers; otherwise (and when ECC fails or jumps) keep "
            "the feature homography (false: drop such frames)",
        ),
    )
    version = "2"

    def run(self, ctx: StageContext, capture: Capture, alignment: Alignment):
        config = EccConfig.from_params(ctx.params)
        ref_index = capture.reference
        reference = capture.load(ref_index)
        region, how = config.region_of(reference)  # the sample is found in colour
        reference = capture.load_grey(ref_index)  # ECC reads only grey
        homographies = dict(alignment.homographies)
        dropped = dict(alignment.dropped)
        info = {i: dict(v) for i, v in alignment.info.items()}
        todo = [i for i in alignment.aligned if i != ref_index]
        residuals = {}

        def refine(i):
            image, why = capture.try_load_grey(i)
            if image is None:
                return f"cannot load frame: {why}", None, None
            entry = dict(info.get(i, {}))
            return refine_frame(
                image,
                reference,
                homographies[i],
                region,
                capture.width,
                capture.height,
                config,
                entry,
                alignment.inliers.get(i),
            ) + (entry,)

        # frames are independent and OpenCV releases the GIL: refined in threads, results
        # taken in frame order (the same as one after another)
        # OpenCV's pool off inside: the warps of the guard and the residual give the same bits
        # in every run (difftex.parallel.opencv_single_threaded)
        with (
            opencv_single_threaded(),
            ThreadPoolExecutor(max_workers=ecc_threads(len(todo))) as pool,
        ):
            results = pool.map(refine, todo)
            for i, (reason, H, entry) in zip(
                todo, ctx.progress(results, len(todo), f"{ctx.stage_id}: ECC")
            ):
                if entry is None:
                    dropped[i] = reason
                    continue
                info[i] = entry
                self.keep_result(i, reason, H, entry, homographies, dropped, residuals)
        info.setdefault(ref_index, {}).update(residual_px=0.0)
        kept = [i for i in todo if i not in dropped]
        statuses = {i: info[i]["refine_status"] for i in todo if "refine_status" in info.get(i, {})}
        ctx.record.update(
            ecc_record(region, how, kept, todo, dropped, alignment.dropped, residuals, statuses)
        )
        if todo and not kept:
            reasons = sorted({dropped[i] for i in todo})
            raise StageError(
                f"ECC refinement dropped all {len(todo)} aligned frames ({'; '.join(reasons[:2])})",
                path=capture.yaml_path,
                fix=f"relax {ctx.stage_id}.max_residual_px or max_shift_px, or use region: all",
            )
        return {
            "alignment": Alignment(
                homographies=homographies,
                dropped=dropped,
                info=info,
                inliers=dict(alignment.inliers),
            )
        }

    @staticmethod
    def keep_result(i, reason, H, entry, homographies, dropped, residuals) -> None:
        """Record frame ``i``'s refinement: its H when there is one, dropped or measured."""
        if H is not None:
            homographies[i] = H
        if reason is not None:
            dropped[i] = reason
            entry["refined"] = False
        else:
            residuals[i] = entry.get("residual_px")
