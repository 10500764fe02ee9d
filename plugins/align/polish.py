"""Sub-pixel polish of a feature homography by sparse optical flow (coarse to fine alignment).

Why: SIFT's cost is its scale-space pyramid, and OpenCV's SIFT doubles the image before building
it, so detection time grows with the working image's area. Features found on a small working
image locate the homography to a pixel or a few at the sample's corners (positions quantised by
the working scale, extrapolated by the fit). Here the homography from a small working size is
polished at full resolution instead:

1. the reference's corners (Shi-Tomasi, :func:`reference_corners`, 400 spread over the image,
   none near clipped highlights) are found once per run, on :func:`flow_image`: high-passed
   grey, so a highlight's smooth rise or an exposure change does not bias the tracks;
2. the frame's flow image is warped onto the reference by the feature homography, so what is
   left between them is a small shift (a pixel or a few) that varies smoothly over the image;
3. pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) tracks every corner whose window lies
   inside the frame and off its clipped highlights from the reference into the warped frame,
   and back again: a track that does not return within ``FORWARD_BACKWARD_PX`` (a highlight
   that moved, an occlusion, a texture with look-alikes nearby) is dropped;
4. the tracked points, mapped back into frame pixels by the inverse homography, and their
   reference corners give a new homography by RANSAC with a one-pixel threshold (OpenCV refines
   the winner on its inliers by Levenberg-Marquardt). ``passes`` > 1 tracks again from it; one
   pass is the default (a second gains little precision for twice the time).

LK with a 25 px window is precise to a fraction of a pixel on textured patches and costs far
less than SIFT at a larger working size (docs/plugins.md, "align", has the figures). The polish
is refused (the feature homography kept, with the reason) when too few tracks survive, when it
leaves the plane (:func:`~.geometry.homography_defect`) or when it would move the inliers
further than ``max_shift_px``: a polish only ever corrects a homography that was already
right.

Reference implementation; its result is tested against the simulator's true homographies.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from difftex.geometry import homography_defect, project_points, resize_transform
from difftex.imaging import SATURATED, as_grey

#: a track must come back to within this distance of its start (flow pixels)
FORWARD_BACKWARD_PX = 0.5
#: sigma (flow pixels) of the local mean the texture image is taken relative to
HIGH_PASS_SIGMA = 4.0


@dataclass
class FlowConfig:
    """Parameters of :func:`refine_homography_flow` (the matcher's ``flow_*`` params)."""

    window: int = 25
    levels: int = 1
    threshold_px: float = 1.0
    min_tracks: int = 30
    max_shift_px: float = 6.0
    passes: int = 1
    size: int | None = 2048
    seed: int = 0


@dataclass
class FlowImage:
    """What the flow sees of one image: ``texture`` (uint8, 128 = the local mean), ``clipped``
    (uint8 0/1, clipped highlight pixels) and ``to_flow`` (3 x 3, full-resolution pixels to
    these images' pixels)."""

    texture: np.ndarray
    clipped: np.ndarray
    to_flow: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.texture.shape


def flow_image(image: np.ndarray, size: int | None = None) -> FlowImage:
    """The :class:`FlowImage` of a BGR float [0, 1] image (or of its grey).

    Downscaled (``INTER_AREA``) so its long side is at most ``size``: a phone's 12 Mpx frame is
    softer per pixel than its texture, and a 25 px window there sees too little structure to
    lock onto.

    High-passed (grey minus its Gaussian blur of ``HIGH_PASS_SIGMA``), then scaled so the
    99th percentile of the texture's magnitude reaches +-120 levels: LK assumes the same
    brightness in both windows, and a highlight's smooth rise across a window (or an exposure
    change) breaks that and biases the track by a fraction of a pixel even where nothing is
    clipped. A linear ramp has no high-pass part, and a dim, flat sample gets
    the same number of grey levels as a contrasty one."""
    grey = as_grey(image)
    height, width = grey.shape
    to_flow = np.eye(3)
    if size is not None and max(width, height) > size:
        scale = size / max(width, height)
        small = (max(1, round(width * scale)), max(1, round(height * scale)))
        grey = cv2.resize(grey, small, interpolation=cv2.INTER_AREA)
        to_flow = resize_transform((width, height), small)
    blur = cv2.GaussianBlur(grey, (0, 0), HIGH_PASS_SIGMA)
    spread = float(np.percentile(np.abs(grey[::4, ::4] - blur[::4, ::4]), 99.0))
    gain = 120.0 / spread if spread > 1e-6 else 1.0
    # one saturating pass, rounding to nearest: 128 + gain * (grey - blur)
    texture = cv2.addWeighted(grey, gain, blur, -gain, 128.0, dtype=cv2.CV_8U)
    return FlowImage(texture, (grey >= SATURATED).astype(np.uint8), to_flow)


def reference_corners(
    reference: FlowImage,
    max_corners: int = 400,
    min_distance: float | None = None,
    quality: float = 0.001,
) -> np.ndarray:
    """(N, 2) float32 Shi-Tomasi corners of the reference, none near clipped highlights (those
    move between views) nor within a window of the border.

    Spread out (``min_distance`` defaults to a 53rd of the image diagonal, 30 px at 1280 x 960):
    a homography is pinned down by points far apart, and tracking costs per point, so a few
    hundred spread corners locate it as well as several times as many clustered ones, for less
    time. ``quality`` is low (a thousandth of the strongest corner's response): the strongest
    corners sit on the sample's outline or a highlight's rim, and a hundredth of theirs leaves a
    smooth texture with a few dozen; weak corners that cannot be tracked fail the
    forward-backward check."""
    texture = reference.texture
    if min_distance is None:
        min_distance = max(8.0, float(np.hypot(*texture.shape)) / 53.0)
    unclipped = 1 - cv2.dilate(reference.clipped, np.ones((7, 7), np.uint8))
    unclipped[:12, :] = 0
    unclipped[-12:, :] = 0
    unclipped[:, :12] = 0
    unclipped[:, -12:] = 0
    corners = cv2.goodFeaturesToTrack(
        texture, max_corners, quality, min_distance, mask=unclipped, blockSize=7
    )
    return np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)


def _track(
    reference: np.ndarray, warped: np.ndarray, points: np.ndarray, config: FlowConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Forward-backward LK: ``(start points, end points)`` of the tracks that came back."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    win = (config.window, config.window)
    p0 = points.reshape(-1, 1, 2).astype(np.float32)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(
        reference, warped, p0, None, winSize=win, maxLevel=config.levels, criteria=criteria
    )
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
        warped, reference, p1, None, winSize=win, maxLevel=config.levels, criteria=criteria
    )
    a, b, back = p0.reshape(-1, 2), p1.reshape(-1, 2), p0b.reshape(-1, 2)
    ok = (
        (st1.ravel() > 0)
        & (st2.ravel() > 0)
        & (np.linalg.norm(back - a, axis=1) < FORWARD_BACKWARD_PX)
    )
    h, w = warped.shape
    ok &= (b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 0] <= w - 1) & (b[:, 1] <= h - 1)
    return a[ok].astype(np.float64), b[ok].astype(np.float64)


def refine_homography_flow(
    frame: FlowImage,
    reference: FlowImage,
    corners: np.ndarray,
    H: np.ndarray,
    config: FlowConfig,
    support: np.ndarray | None = None,
    max_scale: float = 8.0,
    frame_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray | None, dict]:
    """Polish ``H`` (frame -> reference, full-resolution pixels): ``(refined H or None, info)``.

    ``frame``, ``reference``: :func:`flow_image` of the two images (same size and
    ``to_flow``); ``frame_size``: the full-resolution ``(width, height)`` (None: the flow
    image's); ``corners``: :func:`reference_corners` of ``reference``; ``support``: frame pixels
    the feature fit relied on (its inliers), where the polish's shift is measured. ``info``
    holds the number of tracks and inliers, the RMS residual of the inliers (flow pixels), the
    shift (full resolution) and, when None is returned, the reason.
    """
    polished, info, _ = track_homography(
        frame, reference, corners, H, config, support, max_scale, frame_size
    )
    return polished, info


def track_homography(
    frame: FlowImage,
    reference: FlowImage,
    corners: np.ndarray,
    H: np.ndarray,
    config: FlowConfig,
    support: np.ndarray | None = None,
    max_scale: float = 8.0,
    frame_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray | None, dict, np.ndarray | None]:
    """:func:`refine_homography_flow` that also gives the tracks the homography was fitted
    to: ``(H or None, info, (K, 4) float32 rows of frame x, y, reference x, y in
    full-resolution pixels, the last pass's RANSAC inliers, or None)``, the form of
    :attr:`difftex.artifacts.Alignment.inliers` (a later refinement is checked against them)."""
    to_flow = np.asarray(reference.to_flow, np.float64)
    height, width = reference.shape
    fh, fw = frame.shape
    full_w, full_h = frame_size if frame_size is not None else (fw, fh)
    H_full = np.asarray(H, np.float64) / H[2, 2]
    current = to_flow @ H_full @ np.linalg.inv(to_flow)
    current = current / current[2, 2]
    info: dict = {}
    # only corners whose window lies inside the frame, and off its highlights, once mapped there
    pad = config.window / 2.0 + 2.0
    in_frame = project_points(np.linalg.inv(current), corners)
    seen = (
        np.all(np.isfinite(in_frame), axis=1)
        & (in_frame[:, 0] >= pad)
        & (in_frame[:, 1] >= pad)
        & (in_frame[:, 0] <= fw - 1 - pad)
        & (in_frame[:, 1] <= fh - 1 - pad)
    )
    glare = cv2.dilate(frame.clipped, np.ones((config.window, config.window), np.uint8))
    xy = np.round(in_frame[seen]).astype(np.int64)
    seen[np.nonzero(seen)[0][glare[xy[:, 1], xy[:, 0]] > 0]] = False
    points = corners[seen]
    for _ in range(max(1, config.passes)):
        warped = cv2.warpPerspective(
            frame.texture,
            current,
            (width, height),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        ref_pts, warped_pts = _track(reference.texture, warped, points, config)
        info["flow_tracks"] = int(len(ref_pts))
        if len(ref_pts) < config.min_tracks:
            info["flow_reason"] = (
                f"{len(ref_pts)} flow tracks survive the forward-backward "
                f"check (need {config.min_tracks})"
            )
            return None, info, None
        src = project_points(np.linalg.inv(current), warped_pts)
        cv2.setRNGSeed(int(config.seed))
        H_new, mask = cv2.findHomography(
            src.astype(np.float32),
            ref_pts.astype(np.float32),
            cv2.RANSAC,
            config.threshold_px,
            maxIters=2000,
            confidence=0.999,
        )
        if H_new is None or mask is None or abs(H_new[2, 2]) < 1e-12:
            info["flow_reason"] = "no homography fits the flow tracks"
            return None, info, None
        inl = mask.ravel().astype(bool)
        info["flow_inliers"] = int(inl.sum())
        if inl.sum() < config.min_tracks:
            info["flow_reason"] = (
                f"{int(inl.sum())} flow tracks agree within "
                f"{config.threshold_px:g} px (need {config.min_tracks})"
            )
            return None, info, None
        current = np.asarray(H_new, np.float64) / H_new[2, 2]
        residual = np.linalg.norm(project_points(current, src[inl]) - ref_pts[inl], axis=1)
        info["flow_rmse_px"] = round(float(np.sqrt(np.mean(residual**2))), 4)
        support_pts = src[inl]
    polished = np.linalg.inv(to_flow) @ current @ to_flow
    polished = polished / polished[2, 2]
    support_full = project_points(np.linalg.inv(to_flow), support_pts)
    check = support if support is not None and len(support) else support_full
    shift = float(
        np.max(
            np.linalg.norm(project_points(polished, check) - project_points(H_full, check), axis=1)
        )
    )
    info["flow_shift_px"] = round(shift, 4)
    if shift > config.max_shift_px:
        info["flow_reason"] = (
            f"the polish would move the feature inliers by {shift:.2f} px "
            f"(more than {config.max_shift_px:g}, flow_max_shift_px)"
        )
        return None, info, None
    defect = homography_defect(polished, full_w, full_h, points=support_full, max_scale=max_scale)
    if defect is not None:
        info["flow_reason"] = f"polished homography is degenerate: {defect}"
        return None, info, None
    pairs = np.hstack([support_full, project_points(np.linalg.inv(to_flow), ref_pts[inl])])
    return polished, info, pairs.astype(np.float32)
