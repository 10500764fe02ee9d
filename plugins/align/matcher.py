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
  near where that first homography sends each feature (guided matching, :func:`.features.rematch`),
  which recovers it, while a wrong first homography finds no support and stays dropped;
- each accepted homography is then polished at full resolution by optical flow (``polish:
  flow``, :mod:`.polish`): Lucas-Kanade tracks of the reference's corners into the frame
  warped by it, and a RANSAC refit. Features on a small working image and the polish cost less
  than features on a larger one (OpenCV's SIFT doubles its input, so its cost grows with the
  working area) and land closer to the truth (docs/plugins.md, "align", has the figures).

Grazing views: SIFT is invariant to scale and rotation, not to the foreshortening of a view at
60-75 degrees from the normal, and loses such frames. ``affine: fallback`` (``matcher.sift``,
``matcher.guided``) tries affine-invariant features on them (:class:`AffineFeatures`: ASIFT,
SIFT on simulated tilts of both images, the reference's computed once per run) and keeps the fit
with more inliers; ``always`` tries them on every frame.

A frame that cannot be aligned is dropped with its reason (too few features, matches or inliers;
a degenerate homography, see :func:`difftex.geometry.homography_defect`); every
estimated homography is kept in the Alignment even when the frame is then dropped.

Matching is deterministic: OpenCV's RNG (used by FLANN's kd-trees and by RANSAC) is seeded from
``ctx.stage_seed()`` and the frame index before each use, so a frame's result does not depend on
which other frames were matched before it.

Reference function: :func:`.features.align_to_reference` (one frame against precomputed
reference features, in :mod:`.features`); :func:`match_pair` wraps it for two images.
"""

from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from difftex.artifacts import Alignment, Selection
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import camera_from_world
from difftex.params import Param
from difftex.stage import Stage

from .features import (
    DescriptorIndex,
    Features,
    FrameAlignment,
    MatchConfig,
    _draw_matches,
    align_to_reference,
    find_features,
)
from .matcher_params import MAX_FEATURES, affine_params, common_params
from .polish import FlowConfig, FlowImage, flow_image, reference_corners, refine_homography_flow

#: most inlier matches a frame's alignment carries to the refinement (its consistency check)
CARRIED_INLIERS = 1000


def flow_config(p: dict, full_long: int, work_long: int) -> FlowConfig:
    """The flow polish's settings from the stage params, for frames whose long side is
    ``full_long`` pixels and features found at ``work_long``: the feature homography's error
    grows with the downscale between them, and so do the LK pyramid (in flow pixels) and the
    shift allowed (in full-resolution pixels)."""
    flow_long = min(full_long, p["flow_size"] or full_long)
    levels = p["flow_levels"]
    if levels is None:
        levels = max(1, math.ceil(math.log2(max(flow_long / work_long, 1.0))))
    return FlowConfig(
        window=p["flow_window"],
        levels=levels,
        size=p["flow_size"],
        max_shift_px=p["flow_max_shift_px"] * max(full_long / work_long, 1.0),
    )


def working_size(p: dict, width: int, height: int) -> int | None:
    """The long side features are found at: ``working_size``, but never a downscale beyond
    ``max_downscale`` (a 12 Mpx frame at 640 px keeps too few features of a fine texture)."""
    if p["working_size"] is None:
        return None
    return max(p["working_size"], math.ceil(max(width, height) / p["max_downscale"]))


@dataclass(frozen=True)
class DetectConfig:
    """How the matcher finds a frame's features (:func:`.features.find_features`): the stage's
    detection params, with the working size resolved for the capture's frames."""

    working_size: int | None
    contrast: str
    max_features: int | None
    stretch_below: int
    keep_images: bool = False
    pyramid_scale: float | None = None

    @classmethod
    def from_params(
        cls,
        p: dict,
        width: int,
        height: int,
        keep_images: bool = False,
        pyramid_scale: float | None = None,
    ) -> DetectConfig:
        return cls(
            working_size(p, width, height),
            p["contrast"],
            p["max_features"],
            p["stretch_below"],
            keep_images,
            pyramid_scale,
        )

    def find(self, detector, image: np.ndarray) -> tuple[Features, tuple[int, int], bool]:
        """``(features, working (width, height), stretched)`` of one image."""
        return find_features(
            detector,
            image,
            self.working_size,
            self.contrast,
            self.max_features,
            self.stretch_below,
            self.keep_images,
            self.pyramid_scale,
        )


@dataclass(frozen=True)
class FlowReference:
    """What the flow polish needs of the reference, computed once per run: its
    :class:`.polish.FlowImage`, the corners tracked from it, and the settings."""

    image: FlowImage
    corners: np.ndarray
    config: FlowConfig


def match_config(p: dict, seed: int = 0) -> MatchConfig:
    """The :class:`.features.MatchConfig` of the stage params ``p``."""
    return MatchConfig(
        ratio=p["ratio"],
        estimator=p["estimator"],
        ransac_threshold=p["ransac_threshold"],
        min_inliers=p["min_inliers"],
        max_iters=p["max_iters"],
        confidence=p["confidence"],
        max_scale=p["max_scale"],
        seed=seed,
        rematch=p["rematch"],
        rematch_radius=p["rematch_radius"],
        rematch_from=p["rematch_from"],
        rematch_min_inliers=p["rematch_min_inliers"],
    )


def flow_reference(
    p: dict, reference: np.ndarray, width: int, height: int, work_long: int
) -> FlowReference | None:
    """The polish's reference data for ``reference`` (BGR or grey, ``width`` x ``height``),
    features found at ``work_long``; None when ``polish`` is ``none``."""
    if p["polish"] != "flow":
        return None
    config = flow_config(p, max(width, height), work_long)
    image = flow_image(reference, config.size)
    return FlowReference(image, reference_corners(image), config)


def polish_alignment(
    result: FrameAlignment,
    image: np.ndarray,
    frame: Features,
    flow: FlowReference,
    seed: int,
    max_scale: float,
) -> FrameAlignment:
    """Sub-pixel polish by sparse optical flow (:mod:`.polish`) of ``image`` (BGR or grey); a
    refused polish keeps the feature homography and records why."""
    support = frame.points[result.inliers[:, 0]]
    polished, info = refine_homography_flow(
        flow_image(image, flow.config.size),
        flow.image,
        flow.corners,
        result.H,
        replace(flow.config, seed=seed),
        support,
        max_scale,
        (image.shape[1], image.shape[0]),
    )
    result.info.update(info)
    result.info["polished"] = polished is not None
    if polished is not None:
        result.H = polished
    return result


def obliquity_deg(orientation) -> float | None:
    """Angle (degrees) between the optical axis of a camera with the device -> world quaternion
    ``orientation`` and the plane's normal (world z); None without an orientation."""
    if orientation is None:
        return None
    axis = camera_from_world(orientation).T @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(-axis[2], -1.0, 1.0))))


class AffineFeatures:
    """The affine-invariant (ASIFT) features of one matcher run (``affine`` not ``off``).

    ``cv2.AffineFeature`` around SIFT detects on views of the image tilted by ``sqrt(2)^k``
    (``k < affine_max_tilt``) in several directions each, and maps the keypoints back: a
    foreshortened texture is seen, in one of the views, at nearly the proportions of the
    reference's (itself simulated likewise), where SIFT's descriptors match again. It costs
    one SIFT per view, so it runs on a reduced image (``affine_working_size``), keeps at most
    ``affine_max_features`` features, and only on the frames that need it (``fallback``). The
    reference's features are found once, when the first frame needs them, and shared; each
    thread has its own detector and descriptor index (seeded alike, so results do not depend
    on the threads).
    """

    def __init__(self, p: dict, reference_grey: np.ndarray, base_seed: int):
        self.p, self.base_seed = p, base_seed
        self.detect = DetectConfig(
            p["affine_working_size"], p["contrast"], p["affine_max_features"], p["stretch_below"]
        )
        self._reference_grey = reference_grey
        self._reference: Features | None = None
        self._lock = threading.Lock()

    def detector(self):
        # per view: a share of the total, the strongest over all views are kept at the end
        sift = cv2.SIFT_create(
            nfeatures=max(100, self.p["affine_max_features"] // 4),
            contrastThreshold=self.p["contrast_threshold"],
            enable_precise_upscale=True,
        )
        return cv2.AffineFeature_create(sift, maxTilt=self.p["affine_max_tilt"])

    def reference(self, detector) -> Features:
        with self._lock:
            if self._reference is None:
                self._reference = self.detect.find(detector, self._reference_grey)[0]
                self._reference_grey = None
            return self._reference

    def match(
        self, local, grey: np.ndarray, config: MatchConfig, width: int, height: int
    ) -> tuple[FrameAlignment, Features]:
        """One frame (grey) against the reference by affine features: ``(result, features)``."""
        if not hasattr(local, "affine_detector"):
            local.affine_detector = self.detector()
        reference = self.reference(local.affine_detector)
        if len(reference) < 2:
            return FrameAlignment(None, "reference has too few affine features", {}), reference
        if not hasattr(local, "affine_index"):
            local.affine_index = DescriptorIndex(
                reference.descriptors, False, self.p["matcher"], self.base_seed, 32
            )
        frame = self.detect.find(local.affine_detector, grey)[0]
        result = align_to_reference(frame, reference, local.affine_index, config, width, height)
        return result, frame


class _FrameJob:
    """Aligns one frame (by index) to the reference; called from several threads at once.

    Each worker thread has its own detector and reference index, built from the same seed,
    and each frame seeds OpenCV's (thread-local) RNG from its own index, so the result is the
    same for any number of threads.
    """

    def __init__(
        self,
        stage: FeatureMatcher,
        p: dict,
        capture: Capture,
        reference: Features,
        detect: DetectConfig,
        config: MatchConfig,
        flow: FlowReference | None,
        base_seed: int,
        affine: AffineFeatures | None = None,
    ):
        self.stage, self.p, self.capture, self.reference = stage, p, capture, reference
        self.detect, self.config, self.flow, self.base_seed = detect, config, flow, base_seed
        self.affine = affine
        self.local = threading.local()

    def tools(self):
        local = self.local
        if not hasattr(local, "detector"):
            local.detector = self.stage.make_detector(self.p)
            local.index = DescriptorIndex(
                self.reference.descriptors,
                self.stage.binary,
                self.p["matcher"],
                self.base_seed,
                self.p["flann_checks"],
            )
        return local.detector, local.index

    def __call__(self, i: int):
        """``(i, FrameAlignment or None, reason it is None, features, seconds)``."""
        capture = self.capture
        if not 0 <= i < len(capture.frames):
            return i, None, f"not a frame of this capture ({len(capture.frames)} frames)", None, 0.0
        start = time.perf_counter()
        grey, why = capture.try_load_grey(i)  # only the grey is used: no float colour frame
        if grey is None:
            return i, None, f"cannot load frame: {why}", None, 0.0
        detector, index = self.tools()
        frame, _, stretched = self.detect.find(detector, grey)
        frame_config = replace(self.config, seed=(self.base_seed + 7919 * (i + 1)) & 0x7FFFFFFF)
        result = align_to_reference(
            frame, self.reference, index, frame_config, capture.width, capture.height
        )
        if result.reason is None and self.flow is not None:
            result = polish_alignment(
                result, grey, frame, self.flow, frame_config.seed, self.p["max_scale"]
            )
        reference = self.reference
        if self.affine is not None:
            result, frame, reference = self.try_affine(i, grey, result, frame, frame_config)
        if result.reason is None:  # the scorer's input, while the grey is at hand
            capture.grey_thumbnail(i, capture.thumbnail_size(), grey)
        result.info["stretched"] = stretched
        if result.reason is None:
            result.points = result.inlier_points(frame, reference, CARRIED_INLIERS)
        return i, result, None, frame, time.perf_counter() - start

    def try_affine(self, i: int, grey: np.ndarray, plain: FrameAlignment, frame, config):
        """Frame ``i``'s affine-feature fit where the stage wants one
        (:meth:`FeatureMatcher.affine_wanted`, asked of the plain fit as polished), polished
        likewise and kept where it is better (:meth:`FeatureMatcher.prefer_affine`):
        ``(result, its features, the reference features it was matched to)``; what was tried
        goes into the result's info."""
        capture, stage = self.capture, self.stage
        why = stage.affine_wanted(self.p, capture, i, plain)
        if why is None:
            return plain, frame, self.reference
        affine, affine_frame = self.affine.match(
            self.local, grey, config, capture.width, capture.height
        )
        if affine.reason is None and self.flow is not None:
            affine = polish_alignment(
                affine, grey, affine_frame, self.flow, config.seed, self.p["max_scale"]
            )
        use = stage.prefer_affine(self.p, capture, i, plain, affine)
        notes = {
            "affine_reason": why,
            "affine_inliers": affine.info.get("n_inliers") if affine.H is not None else None,
            "plain_inliers": plain.info.get("n_inliers") if plain.H is not None else None,
            "affine_used": bool(use),
        }
        if not use:
            plain.info.update(notes)
            return plain, frame, self.reference
        affine.info.update(notes, affine_features=len(affine_frame))
        return affine, affine_frame, self.affine.reference(None)


def map_frames(job: _FrameJob, todo: list[int], threads: int | None):
    """``job`` over the frames ``todo``, in order, on ``threads`` threads (None: one per CPU
    core; OpenCV releases the GIL)."""
    workers = max(1, min(threads or os.cpu_count() or 1, len(todo) or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(job, todo)


def collect(
    results, ref_index: int, reference_info: dict, keep_images: bool
) -> tuple[Alignment, dict, list[float]]:
    """The :class:`Alignment` of the frame results (:class:`_FrameJob`), the features and
    inliers of the aligned frames (``keep_images``: for the debug picture) and the seconds
    each frame took."""
    homographies = {ref_index: np.eye(3)}
    dropped: dict[int, str] = {}
    info: dict[int, dict] = {ref_index: reference_info}
    inliers: dict[int, np.ndarray] = {}
    kept: dict[int, tuple[Features, np.ndarray]] = {}
    seconds = []
    for i, result, why, frame, elapsed in results:
        if result is None:
            dropped[i] = why
            continue
        if result.H is not None:
            homographies[i] = result.H
        if result.reason is not None:
            dropped[i] = result.reason
        elif keep_images and not result.info.get("affine_used"):
            # an affine fit's inliers index the affine reference features, not the plain ones
            # the picture draws (and its features keep no working image)
            kept[i] = (frame, result.inliers)
        if result.reason is None and result.points is not None:
            inliers[i] = result.points
        info[i] = result.info
        seconds.append(elapsed)
    alignment = Alignment(homographies=homographies, dropped=dropped, info=info, inliers=inliers)
    return alignment, kept, seconds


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

    def affine_wanted(self, p: dict, capture: Capture, i: int, plain: FrameAlignment) -> str | None:
        """Why frame ``i`` should be tried with affine features, given its plain fit (None:
        it should not). ``always``: every frame; ``fallback``: a failed fit or one with fewer
        than ``affine_below`` inliers, on a frame whose orientation (if known) is at least
        ``affine_min_obliquity_deg`` from the normal."""
        mode = p.get("affine", "off")
        if mode == "always":
            return "always"
        if mode != "fallback":
            return None
        if plain.reason is not None:
            why = "plain fit failed"
        elif plain.info.get("n_inliers", 0) < p["affine_below"]:
            why = f"plain fit has fewer than {p['affine_below']} inliers"
        else:
            why = self.affine_doubt(p, capture, i, plain)
        if why is None:
            return None
        tilt = obliquity_deg(capture.frames[i].orientation)
        if tilt is not None and tilt < p["affine_min_obliquity_deg"]:
            return None
        return why

    def affine_doubt(self, p: dict, capture: Capture, i: int, plain: FrameAlignment) -> str | None:
        """A further reason to doubt a usable plain fit (none here; matcher.guided asks the
        orientation prior)."""
        return None

    def prefer_affine(
        self, p: dict, capture: Capture, i: int, plain: FrameAlignment, affine: FrameAlignment
    ) -> bool:
        """Whether the affine fit replaces the plain one: it is usable and the plain one is
        not, or it has more inliers, unless the flow polish confirmed the plain fit and
        refused the affine one (affine keypoints, found on tilted views, are less precisely
        placed: more of them can still give a homography a pixel off)."""
        if affine.reason is not None:
            return False
        if plain.reason is not None:
            return True
        if plain.info.get("polished") and affine.info.get("polished") is False:
            return False
        return affine.info["n_inliers"] > plain.info["n_inliers"]

    def run(self, ctx, capture: Capture, selection: Selection):
        p = ctx.params
        detect = DetectConfig.from_params(
            p, capture.width, capture.height, ctx.debug_enabled, self.pyramid_scale
        )
        ref_index = capture.reference
        reference_grey = capture.load_grey(ref_index)
        reference, work_size, ref_stretched = detect.find(self.make_detector(p), reference_grey)
        self._require_features(reference, capture, p)
        flow = flow_reference(p, reference_grey, capture.width, capture.height, max(work_size))
        todo = [i for i in dict.fromkeys(int(i) for i in selection.indices) if i != ref_index]
        affine = (
            AffineFeatures(p, reference_grey, ctx.stage_seed())
            if p.get("affine", "off") != "off"
            else None
        )
        job = _FrameJob(
            self, p, capture, reference, detect, match_config(p), flow, ctx.stage_seed(), affine
        )
        results = ctx.progress(
            map_frames(job, todo, p["threads"]), total=len(todo), desc=f"{ctx.stage_id}: matching"
        )
        alignment, kept, seconds = collect(
            results,
            ref_index,
            {"reference": True, "n_features": len(reference), "stretched": ref_stretched},
            ctx.debug_enabled,
        )
        self._write_debug(ctx, reference, kept, alignment.info)
        ctx.record.update(self._record(alignment, ref_index, len(reference), work_size, seconds, p))
        if len(alignment.aligned) == 1 and todo:
            raise self._none_aligned(alignment.dropped, len(todo), capture, ctx.stage_id, p)
        return {"alignment": alignment}

    def _require_features(self, reference: Features, capture: Capture, p: dict) -> None:
        if len(reference) < p["min_inliers"]:
            raise StageError(
                f"the reference frame has only {len(reference)} {self.name} "
                f"features (need {p['min_inliers']})",
                path=capture.yaml_path,
                fix="use a more textured sample or view, raise working_size, or lower min_inliers",
            )

    @staticmethod
    def _record(
        alignment: Alignment,
        ref_index: int,
        n_reference: int,
        work_size,
        seconds: list[float],
        p: dict,
    ) -> dict:
        info, dropped = alignment.info, alignment.dropped
        aligned = [i for i in alignment.homographies if i not in dropped]
        return dict(
            reference=ref_index,
            reference_features=n_reference,
            working_size=list(work_size),
            estimator=p["estimator"],
            aligned=len(aligned),
            dropped=len(dropped),
            polish=p["polish"],
            polished=sum(1 for i in aligned if info[i].get("polished")),
            inliers_median=float(
                np.median([info[i]["n_inliers"] for i in aligned if i != ref_index] or [0])
            ),
            seconds_per_frame=round(float(np.mean(seconds)), 4) if seconds else None,
        )

    @staticmethod
    def _none_aligned(
        dropped: dict, n_todo: int, capture: Capture, stage_id: str, p: dict
    ) -> StageError:
        reasons = sorted(set(dropped.values()))
        return StageError(
            f"none of the {n_todo} selected frames could be aligned to the reference "
            f"({'; '.join(reasons[:2])}{'; ...' if len(reasons) > 2 else ''})",
            path=capture.yaml_path,
            fix=f"relax {stage_id}.min_inliers (now {p['min_inliers']}) or "
            f"{stage_id}.ratio (now {p['ratio']:g}) with --set, or try another matcher",
        )

    def _write_debug(self, ctx, reference: Features, kept: dict, info: dict) -> None:
        if not ctx.debug_enabled or not kept:
            return
        by_inliers = sorted(kept, key=lambda i: (info[i]["n_inliers"], i))
        chosen = by_inliers[len(by_inliers) // 2]
        frame, inliers = kept[chosen]
        ctx.debug("matches", _draw_matches(frame, reference, inliers, chosen))
        ctx.record["debug_frame"] = chosen


class SiftMatcher(FeatureMatcher):
    """SIFT + ratio test + RANSAC homography: the paper's aligner."""

    name = "matcher.sift"
    summary = "SIFT features, ratio test, robust homography to the reference (the paper's)"
    params = (
        common_params(640, 0.75, 4000, "flann")
        + (
            Param(
                "contrast_threshold",
                "float",
                0.04,
                "SIFT contrast threshold",
                minimum=0.0,
                maximum=1.0,
            ),
        )
        + affine_params()
    )

    def make_detector(self, p):
        # precise upscale: OpenCV's default doubling of the first octave shifts every
        # keypoint by a quarter pixel, which shows as corner error at scale changes
        return cv2.SIFT_create(
            nfeatures=p["max_features"] or 0,
            contrastThreshold=p["contrast_threshold"],
            enable_precise_upscale=True,
        )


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
    params = common_params(1280, 0.8, 3000, "brute_force", "usac_accurate") + (
        Param(
            "fast_threshold",
            "int",
            12,
            "FAST corner threshold (grey levels)",
            minimum=1,
            maximum=255,
        ),
        Param("levels", "int", 5, "pyramid levels (scale factor 1.2 each)", minimum=1, maximum=32),
    )

    def make_detector(self, p):
        n = p["max_features"] or MAX_FEATURES
        return cv2.ORB_create(
            nfeatures=n,
            scaleFactor=self.pyramid_scale,
            fastThreshold=p["fast_threshold"],
            nlevels=p["levels"],
        )


class AkazeMatcher(FeatureMatcher):
    """AKAZE (nonlinear scale space, binary MLDB descriptors): robust to blur and scale.
    Default estimator ``usac_accurate``, as for ORB."""

    name = "matcher.akaze"
    summary = "AKAZE binary features, ratio test, robust homography to the reference"
    binary = True
    params = common_params(800, 0.8, 5000, "brute_force", "usac_accurate") + (
        Param(
            "threshold",
            "float",
            0.0003,
            "AKAZE detector response threshold",
            minimum=0.0,
            maximum=1.0,
        ),
    )

    def make_detector(self, p):
        return cv2.xfeatures2d.AKAZE_create(threshold=p["threshold"])


def match_pair(
    image: np.ndarray, reference: np.ndarray, method: str = "sift", seed: int = 0, **params
) -> FrameAlignment:
    """Align one image to a reference outside any pipeline (tests, benchmarks): the stage's
    defaults for ``method`` (sift, orb, akaze) overridden by ``params``."""
    cls = {"sift": SiftMatcher, "orb": OrbMatcher, "akaze": AkazeMatcher}[method]
    p = cls.defaults() | params
    detector = cls().make_detector(p)
    detect = DetectConfig.from_params(
        p, reference.shape[1], reference.shape[0], pyramid_scale=cls.pyramid_scale
    )
    ref, ref_size, _ = detect.find(detector, reference)
    if len(ref) < 2:
        return FrameAlignment(None, f"reference has only {len(ref)} features", {})
    index = DescriptorIndex(ref.descriptors, cls.binary, p["matcher"], seed, p["flann_checks"])
    frame, _, _ = detect.find(detector, image)
    height, width = image.shape[:2]
    result = align_to_reference(frame, ref, index, match_config(p, seed), width, height)
    if result.reason is None:
        flow = flow_reference(p, reference, width, height, max(ref_size))
        if flow is not None:
            result = polish_alignment(result, image, frame, flow, seed, p["max_scale"])
    return result
