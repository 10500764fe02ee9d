"""A frame no ECC candidate converged on, aligned by flow tracks from its correlation candidate
and accepted only if the sample's outline agrees (``matcher.guided``'s ``min_outline_agreement``).

Why: on a weakly textured, glossy sample (varnished wood under the sun: SIFT finds 19 features
on the reference, whose centre is a clipped glint) SIFT aligns no frame, and ECC diverges on
every frame even when it starts from the *true* homography (the wood's grain is nearly
one-dimensional, so its homography Hessian is close to singular, and the glint's noisy rim
sits in the template). The guided matcher's correlation candidate is then 3-30 px off and the
frame was lost: held-out wood in sun kept 2 of 30 frames. Pyramidal Lucas-Kanade on the
reference's Shi-Tomasi corners (:func:`.polish.track_homography`) only needs the corners that
have two-dimensional structure: coarse to fine it brings most of those frames within a pixel of
the truth (train capture: 20 of 39 frames accepted, 0.12-1.29 px at the sample box's corners,
median 0.39).

What it must not do is lock onto the wrong place. A correlation candidate 200 px off gives
tracks just as consistent (45-63 RANSAC inliers within 0.5 px): the tracked corners are the
texture's, and it repeats. The sample's outline does not repeat: :func:`outline_agreement`
correlates the gradient magnitudes of the reference and the warped frame on a band along the
reference's segmented outline, side by side, and takes the worst side (a shift along a repeated
texture leaves the sides parallel to it in place). Right homographies read 0.37-0.70 there
(what the true homographies read, to 0.05), the one 200 px off -0.01, a checker one period off
below 0.1. A rescued homography needs ``min_outline_agreement`` (0.15), and its coarse pass may
move the candidate no further than the prior's candidate may drift (``max_disagreement`` of
the diagonal).

Its support is recorded as :data:`FLOW_TRACKS` with the tracks as ``Alignment.inliers``, so the
refinement treats it like a feature homography: ECC may improve it, never move it away from the
tracks, and a failed ECC keeps it. Figures: docs/best.md, "Flow rescue".
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from difftex.geometry import warp_to_reference

from .polish import FlowConfig, FlowImage, flow_image, reference_corners, track_homography

#: ``Alignment.info[i]["support"]`` of a homography found by flow tracks from the orientation
#: prior's correlation candidate (the tracks are its ``Alignment.inliers``)
FLOW_TRACKS = "flow tracks from the orientation prior"
#: half-width (px) of the band along the reference's outline that :func:`outline_agreement` sees
OUTLINE_BAND_PX = 4
#: Gaussian (px) the images are smoothed with before their gradient magnitude is taken
OUTLINE_SMOOTH_PX = 1.0
#: long side of the flow images (:func:`.polish.flow_image`; the matcher's flow_size default)
FLOW_SIZE = FlowConfig().size
#: the coarse pass: pyramid levels, passes, RANSAC threshold (flow pixels)
COARSE = (3, 2, 1.0)
#: the fine pass from the coarse result: levels, passes, threshold, and how far it may move it
FINE = (1, 2, 0.5, 3.0)


def outline_band(mask: np.ndarray, half_width: int = OUTLINE_BAND_PX) -> np.ndarray:
    """Bool mask of the pixels within ``half_width`` px of the outline of ``mask`` (bool)."""
    m = np.asarray(mask, np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * half_width + 1, 2 * half_width + 1))
    return cv2.dilate(m, kernel).astype(bool) & ~cv2.erode(m, kernel).astype(bool)


def _gradient_magnitude(grey: np.ndarray) -> np.ndarray:
    smooth = cv2.GaussianBlur(np.asarray(grey, np.float32), (0, 0), OUTLINE_SMOOTH_PX)
    return cv2.magnitude(cv2.Sobel(smooth, cv2.CV_32F, 1, 0), cv2.Sobel(smooth, cv2.CV_32F, 0, 1))


def outline_sides(mask: np.ndarray, band: np.ndarray) -> np.ndarray:
    """Per pixel of ``band``, which way the outline of ``mask`` faces there: 0-3 for the
    outward normal's quadrant (right, down, left, up), -1 off the band. A shift along one side
    leaves that side's edge where it was; the sides across it see the shift."""
    smooth = cv2.GaussianBlur(np.asarray(mask, np.float32), (0, 0), 2.0 * OUTLINE_BAND_PX)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1)
    # outward: the mask decreases outwards, so the normal is minus the gradient
    angle = np.arctan2(-gy, -gx)
    quadrant = np.floor((angle + np.pi / 4) / (np.pi / 2)).astype(np.int8) % 4
    return np.where(band, quadrant, -1).astype(np.int8)


def outline_agreement(
    frame: np.ndarray, reference: np.ndarray, sides: np.ndarray, H: np.ndarray
) -> float:
    """Reference function: how well the sample's outline in ``frame`` warped by ``H`` (grey
    float images; frame -> reference) lies on the reference's: the NCC of the two images'
    gradient magnitudes over each side of the outline band (``sides``, :func:`outline_sides`),
    the lowest over the sides that hold at least a tenth of the band's pixels the warped frame
    covers; NaN when it covers fewer than half of them or every side is constant.

    Gradient magnitude rather than intensity: the outline is an edge whatever its sign and
    whatever the view's exposure or sheen, and the table's flat grey contributes nothing but
    where the edge is. The lowest side rather than the whole band: a homography shifted along
    a repeated texture keeps the sides parallel to the shift on the band (a checker one period
    off: 0.54 over the whole band), and only the sides across it show the shift."""
    ys, xs = np.nonzero(sides >= 0)
    if xs.size == 0:
        return float("nan")
    h, w = reference.shape[:2]
    pad = 4 * int(np.ceil(OUTLINE_SMOOTH_PX)) + 2
    x0, y0 = max(0, xs.min() - pad), max(0, ys.min() - pad)
    x1, y1 = min(w, xs.max() + 1 + pad), min(h, ys.max() + 1 + pad)
    T = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
    warped, valid = warp_to_reference(frame, T @ np.asarray(H, np.float64), (x1 - x0, y1 - y0))
    side = np.where(valid, sides[y0:y1, x0:x1], -1)
    covered = int((side >= 0).sum())
    if covered < 0.5 * xs.size:
        return float("nan")
    a_all = _gradient_magnitude(reference[y0:y1, x0:x1])
    b_all = _gradient_magnitude(warped)
    lowest = float("nan")
    for k in range(4):
        on = side == k
        if on.sum() < 0.1 * covered:
            continue
        a = a_all[on].astype(np.float64)
        b = b_all[on].astype(np.float64)
        a -= a.mean()
        b -= b.mean()
        denom = float(np.sqrt((a * a).sum() * (b * b).sum()))
        if denom <= 1e-12:
            continue
        value = float((a * b).sum() / denom)
        lowest = value if not np.isfinite(lowest) else min(lowest, value)
    return lowest


@dataclass(frozen=True)
class RescueReference:
    """What every rescue of one run needs of the reference: its grey image, flow image and
    corners, and the sides of the band along its segmented outline (:func:`outline_sides`)."""

    grey: np.ndarray
    flow: FlowImage
    corners: np.ndarray
    sides: np.ndarray

    @classmethod
    def of(cls, grey: np.ndarray, sample_mask: np.ndarray) -> RescueReference:
        flow = flow_image(grey, FLOW_SIZE)
        sides = outline_sides(sample_mask, outline_band(sample_mask))
        return cls(grey, flow, reference_corners(flow), sides)


def rescue_by_flow(
    frame: np.ndarray,
    reference: RescueReference,
    H_start: np.ndarray,
    max_drift_px: float,
    min_outline_agreement: float,
    seed: int = 0,
) -> tuple[np.ndarray | None, dict, np.ndarray | None]:
    """``(H, info, tracks)``: ``H_start`` (frame -> reference, a correlation candidate) carried
    by flow tracks coarse to fine (:data:`COARSE`, then :data:`FINE`), or ``(None, info, None)``
    with ``info["flow_rescue"]`` saying why not: too few tracks, a coarse pass that moves the
    candidate by more than ``max_drift_px`` at its tracks, or an outline agreement below
    ``min_outline_agreement``. ``tracks``: the fine pass's inlier tracks
    (:func:`.polish.track_homography`)."""
    info: dict = {}
    moving = flow_image(frame, FLOW_SIZE)
    h, w = frame.shape[:2]
    H = H_start
    for name, (levels, passes, threshold), shift in (
        ("coarse", COARSE, max_drift_px),
        ("fine", FINE[:3], FINE[3]),
    ):
        config = FlowConfig(
            levels=levels, passes=passes, threshold_px=threshold, max_shift_px=shift, seed=seed
        )
        H, step, tracks = track_homography(
            moving, reference.flow, reference.corners, H, config, frame_size=(w, h)
        )
        if H is None:
            info["flow_rescue"] = f"{name} tracks: {step.get('flow_reason')}"
            return None, info, None
    info["flow_rescue_tracks"] = int(len(tracks))
    info["flow_rescue_rmse_px"] = step.get("flow_rmse_px")
    agreement = outline_agreement(frame, reference.grey, reference.sides, H)
    info["outline_agreement"] = round(agreement, 4) if np.isfinite(agreement) else None
    if not np.isfinite(agreement) or agreement < min_outline_agreement:
        info["flow_rescue"] = (
            f"the sample's outline does not agree under the tracked homography (gradient "
            f"NCC {agreement:.2f} on the outline, min_outline_agreement "
            f"{min_outline_agreement:g}): the tracks locked onto repeated texture"
        )
        return None, info, None
    info["flow_rescue"] = "aligned"
    return H, info, tracks
