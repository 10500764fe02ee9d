"""Matcher stages: align every selected frame to the reference by a feature-based homography.

The paper aligns each frame to the reference with SIFT features and a RANSAC homography
(``matcher.sift``); ORB (``matcher.orb``) and AKAZE (``matcher.akaze``) are faster binary-feature
variants. This is the pipeline's hot path, so the work is arranged for speed:

- features are found on a *working resolution* (``working_size``: the long side in pixels) and
  their positions mapped back to full-resolution pixels, so the robust fit, its threshold and the
  resulting homography are all in full-resolution pixels;
- the reference's features are computed once and indexed once (FLANN kd-trees for SIFT, a
  brute-force Hamming matcher for binary descriptors), each frame is only queried against it;
- Lowe's ratio test keeps distinctive matches; a robust estimator (``estimator``: OpenCV's
  RANSAC as in the paper, or one of its USAC variants) fits the homography;
- a frame whose fit falls short of ``min_inliers`` (a feature-poor or repetitive sample: the
  ratio test throws away every grout crossing, since each has look-alikes) is matched again
  near where that first homography sends each feature (guided matching, :func:`rematch`),
  which recovers it, while a wrong first homography finds no support and stays dropped;
- each accepted homography is then polished at full resolution by optical flow (``polish:
  flow``, :mod:`.flow_refine`): Lucas-Kanade tracks of the reference's corners into the frame
  warped by it, and a RANSAC refit. Features on a 640 px image and the polish cost less than
  features on a 1024 px one (OpenCV's SIFT doubles its input, so its cost grows with the working
  area) and land 4x closer to the truth (studio 1280 x 960: median 0.15 px over the sample
  against 0.6 px at 1024 without it).

A frame that cannot be aligned is dropped with its reason (too few features, matches or inliers;
a degenerate homography, see :func:`difftex.plugins.geometry.homography_defect`); every
estimated homography is kept in the Alignment even when the frame is then dropped.

Matching is deterministic: OpenCV's RNG (used by FLANN's kd-trees and by RANSAC) is seeded from
``ctx.stage_seed()`` and the frame index before each use, so a frame's result does not depend on
which other frames were matched before it.

Reference function: :func:`align_to_reference` (one frame against precomputed reference features);
:func:`match_pair` wraps it for two images.
"""
from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from difftex.artifacts import Alignment, Selection
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param
from difftex.stage import Stage

from .polish import FlowConfig, flow_image, reference_corners, refine_homography_flow
from difftex.imaging import as_grey
from difftex.geometry import (homography_corner_error, homography_defect, project_points,
                       resize_transform)

#: robust estimators of cv2.findHomography by parameter value
ESTIMATORS = {
    "ransac": cv2.RANSAC,
    "lmeds": cv2.LMEDS,
    "rho": cv2.RHO,
    "usac_default": cv2.USAC_DEFAULT,
    "usac_parallel": cv2.USAC_PARALLEL,
    "usac_fast": cv2.USAC_FAST,
    "usac_accurate": cv2.USAC_ACCURATE,
    "usac_prosac": cv2.USAC_PROSAC,
    "usac_magsac": cv2.USAC_MAGSAC,
}


def _akaze_create(**kwargs):
    """AKAZE lives in the main module in OpenCV 4 and in xfeatures2d in OpenCV 5."""
    factory = getattr(cv2, "AKAZE_create", None)
    if factory is None:
        factory = cv2.xfeatures2d.AKAZE_create
    return factory(**kwargs)


@dataclass
class Features:
    """Keypoints of one image: ``points`` in full-resolution pixels (N, 2) float64, ``points_work``
    in working-resolution pixels (for drawing), ``descriptors`` (N, D), and the working image."""

    points: np.ndarray
    points_work: np.ndarray
    descriptors: np.ndarray | None
    responses: np.ndarray
    work_image: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class MatchConfig:
    """Everything :func:`align_to_reference` needs besides the images (the stage's params)."""

    ratio: float = 0.75
    estimator: str = "ransac"
    ransac_threshold: float = 3.0
    min_inliers: int = 15
    max_iters: int = 2000
    confidence: float = 0.995
    max_scale: float = 8.0
    seed: int = 0
    rematch: bool = True
    rematch_radius: float = 0.01
    rematch_from: int = 6
    rematch_min_inliers: int = 30


@dataclass
class FrameAlignment:
    """Result for one frame: ``H`` (None if no homography was estimated), ``reason`` (None if
    usable), ``info`` (JSON-able numbers), ``inliers`` (K, 2) index pairs frame -> reference."""

    H: np.ndarray | None
    reason: str | None
    info: dict
    inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def working_grey(image: np.ndarray, working_size: int | None,
                 contrast: str = "stretch") -> tuple[np.ndarray, np.ndarray]:
    """``image`` (BGR float [0,1], or its grey already) as the uint8 grey picture features are
    found on, and the 3 x 3 map from full-resolution to working pixels.

    Downscaled (``INTER_AREA``, never enlarged) so the long side is ``working_size``.
    ``contrast="stretch"`` maps the 1st..99th grey percentile to 0..255 first: detectors threshold
    absolute contrast, and a dim, low-contrast material (bare concrete) otherwise yields a handful
    of features; a linear stretch moves no edge, so positions are unaffected.
    """
    grey = as_grey(image)
    height, width = grey.shape
    size = (width, height)
    if working_size is not None and max(width, height) > working_size:
        scale = working_size / max(width, height)
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    if contrast == "stretch":
        lo, hi = np.percentile(grey[::4, ::4], (1.0, 99.0))
        if hi - lo > 1e-6:
            grey = (grey - lo) * (1.0 / (hi - lo))
    grey8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return grey8, resize_transform((width, height), size)


def detect_features(detector, grey: np.ndarray, to_work: np.ndarray,
                    max_features: int | None, keep_image: bool = False,
                    pyramid_scale: float | None = None) -> Features:
    """Detect and describe; keep the ``max_features`` strongest; map positions to full res.

    ``pyramid_scale``: for detectors that report a level-``L`` keypoint at ``u * scale**L``
    (ORB), the half-pixel shift of the pixel-centre convention, ``0.5 * (scale**L - 1)``, is
    added back; left alone it biases coarse-level points towards the top-left and costs ORB
    about half a pixel at the image corners.
    """
    keypoints, descriptors = detector.detectAndCompute(grey, None)
    n = len(keypoints)
    pts = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(n, 2)
    resp = np.array([kp.response for kp in keypoints], dtype=np.float64)
    if pyramid_scale is not None and n:
        level = np.array([kp.octave for kp in keypoints], dtype=np.float64)
        pts += 0.5 * (pyramid_scale ** level - 1.0)[:, None]
    if max_features is not None and n > max_features:
        keep = np.sort(np.argsort(-resp, kind="stable")[:max_features])
        pts, resp, descriptors = pts[keep], resp[keep], descriptors[keep]
    full = project_points(np.linalg.inv(to_work), pts) if len(pts) else pts
    return Features(full, pts, descriptors, resp, grey if keep_image else None)


def find_features(detector, image: np.ndarray, working_size: int | None, contrast: str,
                  max_features: int | None, stretch_below: int = 500, keep_image: bool = False,
                  pyramid_scale: float | None = None) -> tuple[Features, tuple[int, int], bool]:
    """Features of one frame: ``(features, working (width, height), stretched)``.

    ``contrast``: ``none`` or ``stretch`` (see :func:`working_grey`), or ``auto``: as is, and
    again stretched if that found fewer than ``stretch_below`` features. Stretching every image
    would triple the features (and the time) on an already contrasty wood grain; not stretching
    leaves a dim concrete with a dozen.
    """
    first = "stretch" if contrast == "stretch" else "none"
    grey, to_work = working_grey(image, working_size, first)
    features = detect_features(detector, grey, to_work, max_features, keep_image, pyramid_scale)
    stretched = first == "stretch"
    if contrast == "auto" and len(features) < stretch_below:
        grey, to_work = working_grey(image, working_size, "stretch")
        features = detect_features(detector, grey, to_work, max_features, keep_image,
                                   pyramid_scale)
        stretched = True
    return features, (grey.shape[1], grey.shape[0]), stretched


class DescriptorIndex:
    """The reference descriptors, indexed once and queried for each frame's two nearest
    neighbours. ``flann``: FLANN kd-trees (float) or LSH (binary) through ``cv2.flann_Index``,
    whose answers come back as arrays; ``brute_force``: ``cv2.BFMatcher`` (L2 or Hamming).

    FLANN's random tree splits draw from OpenCV's RNG, which is seeded here, so the index (and
    every answer) is the same on every run.
    """

    def __init__(self, descriptors: np.ndarray, binary: bool, method: str = "flann",
                 seed: int = 0, checks: int = 32):
        self.binary = binary
        self.method = method
        self.checks = checks
        self.train = descriptors if binary else np.asarray(descriptors, dtype=np.float32)
        cv2.setRNGSeed(int(seed))
        if method == "flann":
            params = (dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1)
                      if binary else dict(algorithm=1, trees=4))
            self.index = cv2.flann_Index(self.train, params)
        else:
            self.index = cv2.BFMatcher(cv2.NORM_HAMMING if binary else cv2.NORM_L2)

    def knn2(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, distances), each (N, 2); index -1 where no neighbour was found."""
        query = query if self.binary else np.asarray(query, dtype=np.float32)
        n = len(query)
        if self.method == "flann":
            idx, dist = self.index.knnSearch(query, 2, params=dict(checks=self.checks))
            idx = np.asarray(idx, np.int64).reshape(n, 2)
            dist = np.asarray(dist, np.float64).reshape(n, 2)
            if not self.binary:
                dist = np.sqrt(np.maximum(dist, 0.0))  # kd-tree answers squared L2
            return idx, dist
        idx = np.full((n, 2), -1, np.int64)
        dist = np.full((n, 2), np.inf)
        for row, pair in enumerate(self.index.knnMatch(query, self.train, k=2)):
            for k, m in enumerate(pair[:2]):
                idx[row, k] = m.trainIdx
                dist[row, k] = m.distance
        return idx, dist


def ratio_matches(index: DescriptorIndex, descriptors: np.ndarray | None,
                  ratio: float) -> np.ndarray:
    """(M, 3) array of (frame index, reference index, distance) passing Lowe's ratio test, one
    match per reference feature (its closest), sorted by distance (best first; USAC_PROSAC
    relies on that order)."""
    if descriptors is None or len(descriptors) == 0 or len(index.train) < 2:
        return np.zeros((0, 3))
    idx, dist = index.knn2(descriptors)
    good = (idx[:, 0] >= 0) & (idx[:, 1] >= 0) & (dist[:, 0] < ratio * dist[:, 1])
    rows = np.column_stack([np.nonzero(good)[0], idx[good, 0], dist[good, 0]]).astype(np.float64)
    if len(rows) == 0:
        return np.zeros((0, 3))
    rows = rows[np.lexsort((rows[:, 0], rows[:, 2]))]
    _, first = np.unique(rows[:, 1], return_index=True)
    return rows[np.sort(first)]


def align_to_reference(frame: Features, reference: Features, index: "DescriptorIndex",
                       config: MatchConfig, width: int, height: int) -> FrameAlignment:
    """Reference function: the homography frame -> reference from precomputed features.

    ``index`` is the :class:`DescriptorIndex` of the reference descriptors; ``width`` and
    ``height`` the frame size. Returns a :class:`FrameAlignment` whose ``reason`` says why the
    frame is unusable, or None. Homographies come back normalised (``H[2, 2] = 1``).
    """
    need = config.min_inliers
    info: dict = {"n_features": len(frame), "n_reference_features": len(reference)}
    if len(frame) < need:
        return FrameAlignment(None, f"too few features: {len(frame)} (need {need}, "
                                    f"min_inliers)", info)
    matches = ratio_matches(index, frame.descriptors, config.ratio)
    info["n_matches"] = len(matches)
    floor = min(need, config.rematch_from) if config.rematch else need
    if len(matches) < max(floor, 4):
        return FrameAlignment(None, f"too few matches: {len(matches)} of {len(frame)} features "
                                    f"pass the ratio test {config.ratio:g} (need {floor}, "
                                    f"{'rematch_from' if floor < need else 'min_inliers'})",
                              info)
    qi = matches[:, 0].astype(np.int64)
    ti = matches[:, 1].astype(np.int64)
    src = frame.points[qi].astype(np.float32)
    dst = reference.points[ti].astype(np.float32)
    H, inl = _robust_homography(src, dst, config)
    if H is None:
        return FrameAlignment(None, f"no homography found by {config.estimator}", info)
    n_inliers = int(inl.sum())
    if config.rematch and config.rematch_from <= n_inliers < need:
        H, inl, matches = rematch(frame, reference, H, inl, matches, config, width, height)
        n_inliers = int(inl.sum())
        qi = matches[:, 0].astype(np.int64)
        ti = matches[:, 1].astype(np.int64)
        src = frame.points[qi].astype(np.float32)
        dst = reference.points[ti].astype(np.float32)
        info["n_guided_matches"] = len(matches)
        need = max(need, config.rematch_min_inliers)
    residual = np.linalg.norm(project_points(H, src[inl]) - dst[inl], axis=1)
    info.update(n_inliers=n_inliers, inlier_ratio=round(n_inliers / len(matches), 4),
                inlier_rmse_px=round(float(np.sqrt(np.mean(residual ** 2))), 4)
                if n_inliers else None)
    inliers = np.column_stack([qi[inl], ti[inl]])
    if n_inliers < need:
        which = "rematch_min_inliers" if "n_guided_matches" in info else "min_inliers"
        return FrameAlignment(H, f"too few inliers: {n_inliers} of {len(matches)} matches within "
                                 f"{config.ransac_threshold:g} px (need {need}, {which})",
                              info, inliers)
    defect = homography_defect(H, width, height, points=src[inl], max_scale=config.max_scale)
    if defect is not None:
        return FrameAlignment(H, f"degenerate homography: {defect}", info, inliers)
    return FrameAlignment(H, None, info, inliers)


def _robust_homography(src: np.ndarray, dst: np.ndarray,
                       config: MatchConfig) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``cv2.findHomography`` with the configured estimator, OpenCV's RNG seeded first:
    ``(H normalised to H[2, 2] = 1, bool inlier mask)`` or ``(None, None)``."""
    cv2.setRNGSeed(int(config.seed))
    H, mask = cv2.findHomography(np.asarray(src, np.float32), np.asarray(dst, np.float32),
                                 ESTIMATORS[config.estimator], config.ransac_threshold,
                                 maxIters=config.max_iters, confidence=config.confidence)
    if H is None or mask is None:
        return None, None
    H = np.asarray(H, dtype=np.float64)
    if abs(H[2, 2]) > 1e-12:
        H = H / H[2, 2]
    return H, mask.ravel().astype(bool)


def rematch(frame: Features, reference: Features, H: np.ndarray, inliers: np.ndarray,
            matches: np.ndarray, config: MatchConfig, width: int,
            height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Guided matching (Hartley & Zisserman, 4.8): grow a first homography's support.

    Used for frames whose first fit has at least ``rematch_from`` but fewer than
    ``min_inliers`` inliers; frames that pass keep the plain result (on small, sharp frames the
    extra, less distinctive guided matches were measured to cost precision).

    A feature-poor or repetitive frame gives a first RANSAC fit to a handful of distinctive
    matches, often clustered, so the homography is loose away from them (tens of pixels on a
    tiled sample). Matching again near where ``H`` sends every feature
    (:func:`guided_matches`, radius ``rematch_radius`` of the image diagonal, then twice the
    RANSAC threshold) finds the many features the global ratio test threw away as ambiguous;
    RANSAC refits on them, and a final least-squares fit to all guided matches within the
    threshold, repeated until that set is stable, removes the bias of RANSAC's minimal sample.

    A wrong first homography predicts unrelated places, where hardly any descriptor is close
    enough (``max_distance``: 1.25 x the largest descriptor distance among the first inliers),
    so its support does not grow and ``min_inliers`` still rejects it. A refit with less
    support than the previous one is not taken. Returns ``(H, inlier mask, matches)``.
    """
    max_distance = float(matches[inliers, 2].max()) * 1.25
    n_inliers = int(inliers.sum())
    for radius in (config.rematch_radius * float(np.hypot(width, height)),
                   2.0 * config.ransac_threshold):
        rows = guided_matches(frame, reference, H, radius, config.ratio, max_distance)
        if len(rows) < max(n_inliers, 4):
            break
        H_g, inl_g = _robust_homography(frame.points[rows[:, 0].astype(np.int64)],
                                        reference.points[rows[:, 1].astype(np.int64)], config)
        if H_g is None or int(inl_g.sum()) < n_inliers:
            break
        H, inliers, matches, n_inliers = H_g, inl_g, rows, int(inl_g.sum())
    src = frame.points[matches[:, 0].astype(np.int64)]
    dst = reference.points[matches[:, 1].astype(np.int64)]
    for _ in range(10):
        H_ls, _ = cv2.findHomography(src[inliers], dst[inliers], 0)
        if H_ls is None or abs(H_ls[2, 2]) < 1e-12:
            break
        H_ls = H_ls / H_ls[2, 2]
        inl_ls = np.linalg.norm(project_points(H_ls, src) - dst, axis=1) < config.ransac_threshold
        if int(inl_ls.sum()) < n_inliers:
            break
        stable = np.array_equal(inl_ls, inliers)
        H, inliers, n_inliers = H_ls, inl_ls, int(inl_ls.sum())
        if stable:
            break
    return H, inliers, matches


def guided_matches(frame: Features, reference: Features, H: np.ndarray, radius: float,
                   ratio: float, max_distance: float) -> np.ndarray:
    """Matches found again with a homography's help (guided matching): ``(M, 3)`` rows of
    (frame index, reference index, distance) as :func:`ratio_matches` returns them.

    Each frame feature is compared only with the reference features within ``radius``
    (full-resolution pixels) of where ``H`` sends it. On a repetitive texture (tiles, grout
    crossings) Lowe's ratio test against the *whole* reference rejects every match, since each
    crossing has look-alikes one period away; against the few features near the predicted
    position it is decisive again. The nearest must still pass the ratio test against the
    second nearest in the neighbourhood, if there is one, and lie within ``max_distance``
    (the caller passes a margin over its RANSAC inliers' distances), so an unrelated feature
    that merely happens to be close is not taken. One match per reference feature (its closest).
    """
    if frame.descriptors is None or len(frame) == 0 or len(reference) == 0:
        return np.zeros((0, 3))
    pred = project_points(H, frame.points)
    finite = np.nonzero(np.all(np.isfinite(pred), axis=1))[0]
    near = cKDTree(reference.points).query_ball_point(pred[finite], radius)
    counts = np.fromiter((len(n) for n in near), np.int64, len(near))
    if counts.sum() == 0:
        return np.zeros((0, 3))
    rows = np.repeat(finite, counts)
    cols = np.concatenate([np.asarray(n, np.int64) for n in near if n])
    fd = np.asarray(frame.descriptors, np.float32)
    rd = np.asarray(reference.descriptors, np.float32)
    dist = np.empty(len(rows), np.float64)
    for start in range(0, len(rows), 8192):
        sl = slice(start, start + 8192)
        dist[sl] = np.linalg.norm(fd[rows[sl]] - rd[cols[sl]], axis=1)
    order = np.lexsort((cols, dist, rows))
    rows, cols, dist = rows[order], cols[order], dist[order]
    best = np.nonzero(np.r_[True, rows[1:] != rows[:-1]])[0]
    runner_up = np.minimum(best + 1, len(rows) - 1)
    second = np.where(rows[runner_up] == rows[best], dist[runner_up], np.inf)
    second[runner_up == best] = np.inf
    keep = (dist[best] <= max_distance) & (dist[best] < ratio * second)
    out = np.column_stack([rows[best][keep], cols[best][keep], dist[best][keep]]).astype(
        np.float64)
    if len(out) == 0:
        return np.zeros((0, 3))
    out = out[np.lexsort((out[:, 0], out[:, 2]))]
    _, first_ref = np.unique(out[:, 1], return_index=True)
    return out[np.sort(first_ref)]


def _high_pass(image: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    grey = cv2.cvtColor(np.asarray(image, np.float32), cv2.COLOR_BGR2GRAY)
    unsaturated = (grey < 0.98).astype(np.uint8)
    return grey - cv2.GaussianBlur(grey, (0, 0), sigma), unsaturated


def refine_homography_ecc(frame: np.ndarray, reference: np.ndarray, H: np.ndarray,
                          iterations: int = 50, eps: float = 1e-6,
                          sigma: float = 4.0) -> np.ndarray | None:
    """Full-resolution ECC refinement (``cv2.findTransformECC``) of ``H`` (frame -> reference),
    or None if it does not converge.

    ECC maximises the correlation over the whole overlap, so it recovers the precision lost to a
    small working resolution. It runs on high-passed grey images (minus a Gaussian blur of
    ``sigma`` px) with saturated pixels masked out: a specular highlight is bright, smooth and
    moves between views, and would otherwise pull the fit towards aligning highlights.
    """
    ref, ref_mask = _high_pass(reference, sigma)
    img, img_mask = _high_pass(frame, sigma)
    warp = np.linalg.inv(H)
    warp = (warp / warp[2, 2]).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, eps)
    try:
        if hasattr(cv2, "findTransformECCWithMask"):
            _, warp = cv2.findTransformECCWithMask(ref, img, ref_mask, img_mask, warp,
                                                   cv2.MOTION_HOMOGRAPHY, criteria, 5)
        else:
            _, warp = cv2.findTransformECC(ref, img, warp, cv2.MOTION_HOMOGRAPHY, criteria,
                                           img_mask, 5)
    except cv2.error:
        return None
    if not np.all(np.isfinite(warp)) or abs(np.linalg.det(warp)) < 1e-12:
        return None
    refined = np.linalg.inv(warp.astype(np.float64))
    return refined / refined[2, 2]


def _draw_matches(frame: Features, reference: Features, inliers: np.ndarray,
                  frame_index: int, limit: int = 300) -> np.ndarray:
    """The paper's Figure 3: inlier matches of one frame (left) against the reference (right)."""
    if len(inliers) > limit:
        inliers = inliers[np.linspace(0, len(inliers) - 1, limit).astype(int)]
    kp_f = [cv2.KeyPoint(float(x), float(y), 4) for x, y in frame.points_work]
    kp_r = [cv2.KeyPoint(float(x), float(y), 4) for x, y in reference.points_work]
    dm = [cv2.DMatch(int(q), int(t), 0.0) for q, t in inliers]
    left = cv2.cvtColor(frame.work_image, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(reference.work_image, cv2.COLOR_GRAY2BGR)
    picture = cv2.drawMatches(left, kp_f, right, kp_r, dm, None, matchColor=(0, 255, 0),
                              singlePointColor=(0, 0, 255))
    cv2.putText(picture, f"frame {frame_index}: {len(dm)} inliers shown", (10, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 255), 2)
    return picture


class FeatureMatcher(Stage):
    """Shared run loop of the matcher stages; subclasses say which detector to build."""

    inputs = {"capture": Capture, "selection": Selection}
    outputs = {"alignment": Alignment}
    binary: bool = False
    #: scale between pyramid levels for detectors whose positions need the half-pixel fix
    pyramid_scale: float | None = None
    version = "2"

    def make_detector(self, params: dict):
        raise NotImplementedError

    def run(self, ctx, capture: Capture, selection: Selection):
        p = ctx.params
        detector = self.make_detector(p)
        base_seed = ctx.stage_seed()
        keep_images = ctx.debug_enabled
        ref_index = capture.reference
        reference_image = capture.load(ref_index)
        work_long = working_size(p, capture.width, capture.height)
        reference_grey = as_grey(reference_image)
        reference, work_size, ref_stretched = find_features(
            detector, reference_grey, work_long, p["contrast"], p["max_features"],
            p["stretch_below"], keep_images, self.pyramid_scale)
        if len(reference) < p["min_inliers"]:
            raise StageError(f"the reference frame has only {len(reference)} {self.name} "
                             f"features (need {p['min_inliers']})", path=capture.yaml_path,
                             fix="use a more textured sample or view, raise working_size, or "
                                 "lower min_inliers")
        config = MatchConfig(ratio=p["ratio"], estimator=p["estimator"],
                             ransac_threshold=p["ransac_threshold"], min_inliers=p["min_inliers"],
                             max_iters=p["max_iters"], confidence=p["confidence"],
                             max_scale=p["max_scale"], rematch=p["rematch"],
                             rematch_radius=p["rematch_radius"],
                             rematch_from=p["rematch_from"],
                             rematch_min_inliers=p["rematch_min_inliers"])
        flow = None
        if p["polish"] == "flow":
            config_flow = flow_config(p, max(capture.width, capture.height), max(work_size))
            reference_flow = flow_image(reference_grey, config_flow.size)
            flow = (reference_flow, reference_corners(reference_flow), config_flow)
        homographies = {ref_index: np.eye(3)}
        dropped: dict[int, str] = {}
        info: dict[int, dict] = {ref_index: {"reference": True, "n_features": len(reference),
                                             "stretched": ref_stretched}}
        kept_for_debug: dict[int, tuple[Features, np.ndarray]] = {}
        seconds = []
        todo = [i for i in dict.fromkeys(int(i) for i in selection.indices) if i != ref_index]
        # Frames are matched concurrently (OpenCV releases the GIL); each worker thread has its
        # own detector and reference index, built from the same seed, and each frame seeds
        # OpenCV's (thread-local) RNG from its own index, so the result is the same for any
        # number of threads.
        local = threading.local()

        def tools():
            if not hasattr(local, "detector"):
                local.detector = self.make_detector(p)
                local.index = DescriptorIndex(reference.descriptors, self.binary, p["matcher"],
                                              base_seed, p["flann_checks"])
            return local.detector, local.index

        def match(i):
            if not 0 <= i < len(capture.frames):
                return i, None, f"not a frame of this capture ({len(capture.frames)} frames)", \
                    None, 0.0
            start = time.perf_counter()
            image, why = capture.try_load(i)
            if image is None:
                return i, None, f"cannot load frame: {why}", None, 0.0
            det, idx = tools()
            grey = as_grey(image)
            frame, _, stretched = find_features(
                det, grey, work_long, p["contrast"], p["max_features"],
                p["stretch_below"], keep_images, self.pyramid_scale)
            frame_config = replace(config, seed=(base_seed + 7919 * (i + 1)) & 0x7FFFFFFF)
            result = align_to_reference(frame, reference, idx, frame_config, capture.width,
                                        capture.height)
            if result.reason is None and flow is not None:
                result = self._polish(result, grey, frame, flow, frame_config.seed, p)
            if result.reason is None and p["refine"]:
                support = frame.points[result.inliers[:, 0]]
                result = self._refine(result, image, reference_image, support, capture, p)
            result.info["stretched"] = stretched
            return i, result, None, frame, time.perf_counter() - start

        workers = max(1, min(p["threads"] or os.cpu_count() or 1, len(todo) or 1))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for i, result, why, frame, elapsed in ctx.progress(
                    pool.map(match, todo), total=len(todo), desc=f"{ctx.stage_id}: matching"):
                if result is None:
                    dropped[i] = why
                    continue
                if result.H is not None:
                    homographies[i] = result.H
                if result.reason is not None:
                    dropped[i] = result.reason
                elif keep_images:
                    kept_for_debug[i] = (frame, result.inliers)
                info[i] = result.info
                seconds.append(elapsed)
        self._write_debug(ctx, reference, kept_for_debug, info)
        aligned = [i for i in homographies if i not in dropped]
        ctx.record.update(
            reference=ref_index, reference_features=len(reference),
            working_size=list(work_size), estimator=p["estimator"],
            aligned=len(aligned), dropped=len(dropped), polish=p["polish"],
            polished=sum(1 for i in aligned if info[i].get("polished")),
            inliers_median=float(np.median([info[i]["n_inliers"] for i in aligned
                                            if i != ref_index] or [0])),
            seconds_per_frame=round(float(np.mean(seconds)), 4) if seconds else None)
        if len(aligned) == 1 and todo:
            reasons = sorted(set(dropped.values()))
            raise StageError(
                f"none of the {len(todo)} selected frames could be aligned to the reference "
                f"({'; '.join(reasons[:2])}{'; ...' if len(reasons) > 2 else ''})",
                path=capture.yaml_path,
                fix=f"relax {ctx.stage_id}.min_inliers (now {p['min_inliers']}) or "
                    f"{ctx.stage_id}.ratio (now {p['ratio']:g}) with --set, or try another "
                    f"matcher")
        return {"alignment": Alignment(homographies=homographies, dropped=dropped, info=info)}

    @staticmethod
    def _polish(result: FrameAlignment, image, frame: Features, flow, seed: int, p):
        """Sub-pixel polish by sparse optical flow (:mod:`.flow_refine`) of ``image`` (BGR or
        grey); a refused polish keeps the feature homography and records why."""
        reference_flow, corners, config = flow
        support = frame.points[result.inliers[:, 0]]
        polished, info = refine_homography_flow(
            flow_image(image, config.size), reference_flow, corners, result.H,
            replace(config, seed=seed), support, p["max_scale"], (image.shape[1], image.shape[0]))
        result.info.update(info)
        result.info["polished"] = polished is not None
        if polished is not None:
            result.H = polished
        return result

    def _refine(self, result: FrameAlignment, image, reference_image, support, capture, p):
        refined = refine_homography_ecc(image, reference_image, result.H)
        shift = None
        if refined is not None and homography_defect(refined, capture.width, capture.height,
                                                     support, p["max_scale"]) is None:
            shift = homography_corner_error(refined, result.H, capture.width, capture.height)
        accepted = shift is not None and shift <= 2 * p["ransac_threshold"]
        result.info["refined"] = accepted
        result.info["refine_shift_px"] = None if shift is None else round(shift, 4)
        if accepted:
            result.H = refined
        return result

    def _write_debug(self, ctx, reference: Features, kept: dict, info: dict) -> None:
        if not ctx.debug_enabled or not kept:
            return
        by_inliers = sorted(kept, key=lambda i: (info[i]["n_inliers"], i))
        chosen = by_inliers[len(by_inliers) // 2]
        frame, inliers = kept[chosen]
        ctx.debug("matches", _draw_matches(frame, reference, inliers, chosen))
        ctx.record["debug_frame"] = chosen


def flow_config(p: dict, full_long: int, work_long: int) -> FlowConfig:
    """The flow polish's settings from the stage params, for frames whose long side is
    ``full_long`` pixels and features found at ``work_long``: the feature homography's error
    grows with the downscale between them, and so do the LK pyramid (in flow pixels) and the
    shift allowed (in full-resolution pixels)."""
    flow_long = min(full_long, p["flow_size"] or full_long)
    levels = p["flow_levels"]
    if levels is None:
        levels = max(1, math.ceil(math.log2(max(flow_long / work_long, 1.0))))
    return FlowConfig(window=p["flow_window"], levels=levels, size=p["flow_size"],
                      max_shift_px=p["flow_max_shift_px"] * max(full_long / work_long, 1.0))


def working_size(p: dict, width: int, height: int) -> int | None:
    """The long side features are found at: ``working_size``, but never a downscale beyond
    ``max_downscale`` (a 12 Mpx frame at 640 px keeps too few features of a fine texture)."""
    if p["working_size"] is None:
        return None
    return max(p["working_size"], math.ceil(max(width, height) / p["max_downscale"]))


def _common_params(working_size: int, ratio: float, max_features: int, matcher: str,
                   estimator: str = "ransac", polish: str = "flow"):
    return (
        Param("working_size", "int", working_size,
              "long side in pixels of the image features are found on (null: full resolution)",
              minimum=64, maximum=65536, nullable=True),
        Param("max_downscale", "float", 4.0,
              "find features at no less than the frame's long side / max_downscale, whatever "
              "working_size says (large frames)", minimum=1.0),
        Param("max_features", "int", max_features,
              "keep at most this many strongest features per frame (null: all)", minimum=4,
              nullable=True),
        Param("ratio", "float", ratio, "Lowe's ratio test: best / second-best distance below this",
              minimum=0.1, maximum=1.0),
        Param("matcher", "str", matcher, "descriptor search: flann (kd-tree / LSH) or brute_force",
              choices=("flann", "brute_force")),
        Param("flann_checks", "int", 32, "FLANN leaves searched per query (more: slower, exact)",
              minimum=1),
        Param("estimator", "str", estimator,
              "robust homography estimator (ransac as in the paper, or OpenCV USAC variants)",
              choices=tuple(ESTIMATORS)),
        Param("ransac_threshold", "float", 3.0,
              "inlier reprojection threshold in full-resolution pixels", minimum=0.1),
        Param("min_inliers", "int", 15, "frames with fewer inliers are dropped", minimum=4),
        Param("rematch", "bool", True,
              "guided matching for frames short of min_inliers: match again near where the first "
              "homography sends each feature (ratio test among neighbours) and refit; recovers "
              "feature-poor and repetitive frames"),
        Param("rematch_radius", "float", 0.01,
              "first guided-matching search radius, a fraction of the image diagonal",
              minimum=0.0, maximum=0.2),
        Param("rematch_from", "int", 6,
              "guided matching starts from a first homography with at least this many inliers "
              "(the result must still reach min_inliers)", minimum=4),
        Param("rematch_min_inliers", "int", 30,
              "inliers a guided re-match must reach (its matches are less distinctive than the "
              "ratio test's: on a small repetitive frame it can lock one period off with 25)",
              minimum=4),
        Param("max_iters", "int", 2000, "maximum robust-estimator iterations", minimum=10,
              maximum=1_000_000),
        Param("confidence", "float", 0.995, "robust-estimator confidence", minimum=0.5,
              maximum=0.999999),
        Param("max_scale", "float", 8.0,
              "drop homographies that scale areas (at the inliers) beyond max_scale^2 or below "
              "its inverse", minimum=1.0),
        Param("contrast", "str", "auto",
              "grey normalisation before detection: stretch (1st..99th percentile to full "
              "range), none, or auto (stretch frames that have fewer than stretch_below "
              "features as they are)", choices=("auto", "stretch", "none")),
        Param("stretch_below", "int", 100, "feature count below which auto stretches",
              minimum=0),
        Param("refine", "bool", False,
              "refine each homography at full resolution by ECC (slower; helps small "
              "working_size)"),
        Param("polish", "str", polish,
              "sub-pixel polish of each homography at full resolution: flow (Lucas-Kanade "
              "tracks of the reference's corners into the warped frame, RANSAC refit; a few ms "
              "a frame, lets a small working_size reach full-resolution precision) or none",
              choices=("none", "flow")),
        Param("flow_window", "int", 25, "Lucas-Kanade window side in pixels (polish: flow)",
              minimum=5, maximum=101),
        Param("flow_levels", "int", None,
              "Lucas-Kanade pyramid levels above the flow's resolution (polish: flow; null: one "
              "per halving from there to the working resolution, at least one)",
              minimum=0, maximum=8, nullable=True),
        Param("flow_size", "int", 2048,
              "long side of the images the flow runs on (polish: flow; larger frames are "
              "downscaled: their pixels are softer than a 25 px window needs; null: full)",
              minimum=64, nullable=True),
        Param("flow_max_shift_px", "float", 3.0,
              "a polish that moves the feature inliers further than this many working-"
              "resolution pixels is refused (polish: flow)", minimum=0.1),
        Param("threads", "int", None,
              "frames matched at once (null: one per CPU core); results do not depend on it",
              minimum=1, nullable=True),
    )


class SiftMatcher(FeatureMatcher):
    """SIFT + ratio test + RANSAC homography: the paper's aligner."""

    name = "matcher.sift"
    summary = "SIFT features, ratio test, robust homography to the reference (the paper's)"
    params = _common_params(640, 0.75, 4000, "flann") + (
        Param("contrast_threshold", "float", 0.04, "SIFT contrast threshold", minimum=0.0),
    )

    def make_detector(self, p):
        # precise upscale: OpenCV's default doubling of the first octave shifts every
        # keypoint by a quarter pixel; this costs a factor ~3 in corner error at scale changes
        return cv2.SIFT_create(nfeatures=p["max_features"] or 0,
                               contrastThreshold=p["contrast_threshold"],
                               enable_precise_upscale=True)


class OrbMatcher(FeatureMatcher):
    """ORB (oriented FAST + rotated BRIEF): several times faster than SIFT, less precise.

    Its detector is cheap and its quadratic brute-force Hamming search is not, so it works at a
    larger resolution (1280) with fewer features (3000) than SIFT: spread over more pixels they
    locate the homography better for the same matching time.

    ORB positions are whole pixels of its pyramid levels, so plain RANSAC's final fit varies
    by a pixel or two with the sample it happened to keep; ``usac_accurate`` (graph-cut RANSAC
    with local optimisation) is the default here for that reason.
    """

    name = "matcher.orb"
    summary = "ORB binary features, ratio test, robust homography to the reference"
    binary = True
    pyramid_scale = 1.2
    params = _common_params(1280, 0.8, 3000, "brute_force", "usac_accurate") + (
        Param("fast_threshold", "int", 12, "FAST corner threshold (grey levels)", minimum=1),
        Param("levels", "int", 5, "pyramid levels (scale factor 1.2 each)", minimum=1),
    )

    def make_detector(self, p):
        n = p["max_features"] or 100000
        return cv2.ORB_create(nfeatures=n, scaleFactor=self.pyramid_scale,
                              fastThreshold=p["fast_threshold"], nlevels=p["levels"])


class AkazeMatcher(FeatureMatcher):
    """AKAZE (nonlinear scale space, binary MLDB descriptors): robust to blur and scale.
    Default estimator ``usac_accurate``, as for ORB."""

    name = "matcher.akaze"
    summary = "AKAZE binary features, ratio test, robust homography to the reference"
    binary = True
    params = _common_params(800, 0.8, 5000, "brute_force", "usac_accurate") + (
        Param("threshold", "float", 0.0003, "AKAZE detector response threshold", minimum=0.0),
    )

    def make_detector(self, p):
        return _akaze_create(threshold=p["threshold"])


def match_pair(image: np.ndarray, reference: np.ndarray, method: str = "sift",
               seed: int = 0, **params) -> FrameAlignment:
    """Align one image to a reference outside any pipeline (tests, benchmarks): the stage's
    defaults for ``method`` (sift, orb, akaze) overridden by ``params``."""
    cls = {"sift": SiftMatcher, "orb": OrbMatcher, "akaze": AkazeMatcher}[method]
    p = cls.defaults() | params
    detector = cls().make_detector(p)
    work_long = working_size(p, reference.shape[1], reference.shape[0])
    ref, ref_size, _ = find_features(detector, reference, work_long, p["contrast"],
                                     p["max_features"], p["stretch_below"],
                                     pyramid_scale=cls.pyramid_scale)
    if len(ref) < 2:
        return FrameAlignment(None, f"reference has only {len(ref)} features", {})
    index = DescriptorIndex(ref.descriptors, cls.binary, p["matcher"], seed, p["flann_checks"])
    frame, _, _ = find_features(detector, image, work_long, p["contrast"],
                                p["max_features"], p["stretch_below"],
                                pyramid_scale=cls.pyramid_scale)
    config = MatchConfig(ratio=p["ratio"], estimator=p["estimator"],
                         ransac_threshold=p["ransac_threshold"], min_inliers=p["min_inliers"],
                         max_iters=p["max_iters"], confidence=p["confidence"],
                         max_scale=p["max_scale"], seed=seed, rematch=p["rematch"],
                         rematch_radius=p["rematch_radius"], rematch_from=p["rematch_from"],
                         rematch_min_inliers=p["rematch_min_inliers"])
    height, width = image.shape[:2]
    result = align_to_reference(frame, ref, index, config, width, height)
    if result.reason is None and p["polish"] == "flow":
        config_flow = flow_config(p, max(width, height), max(ref_size))
        reference_flow = flow_image(reference, config_flow.size)
        flow = (reference_flow, reference_corners(reference_flow), config_flow)
        result = FeatureMatcher._polish(result, image, frame, flow, seed, p)
    return result
