"""``matcher.guided``: SIFT + RANSAC guarded by the orientation-predicted homography.

``matcher.guided``: the frame's orientation (IMU) and the reference's predict the homography up
to the unknown camera distance and aim point (:func:`frame_homography_prior`). The prediction
verifies each SIFT + RANSAC homography (a wrong one disagrees in rotation and perspective,
:func:`prediction_disagreement`) and, where SIFT fails or disagrees, seeds an alternative: the
frame warped by the prediction is registered to the reference by a search over scale with
phase correlation of the whole images (the sample's outline is unique even when its texture
repeats), then refined by ECC. Each candidate is scored by the ECC correlation over the whole
image after refinement, and the better kept. A frame SIFT cannot align and on which no candidate
converges is carried from its correlation candidate by flow tracks and kept when the sample's
outline agrees under the result (:mod:`.rescue`).
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from difftex import run_warnings
from difftex.artifacts import PRIOR_ONLY, Alignment, Selection
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import (
    camera_from_world,
    homography_defect,
    project_points,
    resize_transform,
    warp_to_reference,
)
from difftex.imaging import as_grey, high_pass
from difftex.parallel import opencv_single_threaded
from difftex.params import Param

from .ecc import (
    EccFailure,
    ecc_agreement,
    ecc_threads,
    finest_level,
    reference_segmentation,
    refine_ecc_pyramid,
)
from .matcher import SiftMatcher
from .rescue import FLOW_TRACKS, RescueReference, rescue_by_flow


def frame_homography_prior(K: np.ndarray, q_frame, q_reference) -> np.ndarray:
    """The homography frame -> reference predicted from the two orientations alone.

    Both cameras are placed at the same height ``d = K[0, 0]`` above the plane z = 0 (plane
    units about pixels, as :func:`difftex.plugins.fitter.plane_homography` does), each on its
    own optical axis through the plane's origin: ``C = -(d / cos) a`` for the optical axis
    ``a`` (world) at angle ``cos = -a_z`` to the normal. Then plane -> image is
    ``K [r1, r2, -R C]`` (``R``: world -> camera from the quaternion; yaw bias common to both
    cancels, the plane being invariant under turns about its normal). What the orientations
    cannot tell, the distance ratio and the aim points, is a scale and a shift in the
    reference: :func:`prediction_disagreement` compares up to a similarity.
    """
    d = float(K[0, 0])

    def plane_to_image(q):
        R = camera_from_world(q)
        axis = R.T @ np.array([0.0, 0.0, 1.0])  # optical axis in world coordinates
        if axis[2] >= -1e-6:
            raise ValueError("camera does not look down at the plane")
        centre = -(d / -axis[2]) * axis
        return K @ np.column_stack([R[:, 0], R[:, 1], -R @ centre])

    H = plane_to_image(q_reference) @ np.linalg.inv(plane_to_image(q_frame))
    return H / H[2, 2]


def prediction_disagreement(H: np.ndarray, H_pred: np.ndarray, width: int, height: int) -> float:
    """How far ``H`` is from ``H_pred`` up to the similarity the prediction leaves free: the
    largest distance (px) at the image corners between ``H`` and the best similarity applied
    after ``H_pred`` (least squares at the corners)."""
    corners = np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64
    )
    frame_pts = corners
    a = project_points(H_pred, frame_pts)
    b = project_points(H, frame_pts)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return float("inf")
    M, _ = cv2.estimateAffinePartial2D(a.astype(np.float32), b.astype(np.float32), method=cv2.LMEDS)
    if M is None:
        return float("inf")
    fitted = a @ M[:, :2].T + M[:, 2]
    return float(np.max(np.linalg.norm(fitted - b, axis=1)))


def register_by_correlation(
    frame: np.ndarray,
    reference: np.ndarray,
    H_pred: np.ndarray,
    scales=None,
    working_size: int = 320,
) -> tuple[np.ndarray, float]:
    """The prediction completed by a scale search and phase correlation of the whole images.

    For each scale ``s`` (about the reference's centre) the frame is warped by
    ``S(s) @ H_pred`` at ``working_size`` and phase-correlated with the reference (grey,
    high-passed, Hann window); the peak with the highest response gives the translation.
    Returns ``(H, response)``.
    """
    ref_g = as_grey(reference)
    h, w = ref_g.shape
    scale = min(1.0, working_size / max(w, h))
    size = (max(16, round(w * scale)), max(16, round(h * scale)))
    S = resize_transform((w, h), size)
    ref_small = high_pass(cv2.resize(ref_g, size, interpolation=cv2.INTER_AREA), 2.0)
    img_g = as_grey(frame)
    fh, fw = img_g.shape
    F = resize_transform(
        (fw, fh),
        size if (fw, fh) == (w, h) else (max(16, round(fw * scale)), max(16, round(fh * scale))),
    )
    img_small = cv2.resize(
        img_g,
        (max(16, round(fw * scale)), max(16, round(fh * scale))),
        interpolation=cv2.INTER_AREA,
    )
    window = cv2.createHanningWindow(size, cv2.CV_32F)
    centre = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])
    best = (None, -1.0)
    for s in scales if scales is not None else np.exp(np.linspace(-0.5, 0.5, 21)):
        Z = np.array([[s, 0, (1 - s) * centre[0]], [0, s, (1 - s) * centre[1]], [0, 0, 1.0]])
        Hs = Z @ S @ H_pred @ np.linalg.inv(F)
        warped, valid = warp_to_reference(img_small, Hs, size)
        fill = float(np.median(warped[valid])) if valid.any() else 0.0
        warped = np.where(valid, warped, fill).astype(np.float32)
        (dx, dy), response = cv2.phaseCorrelate(ref_small, high_pass(warped, 2.0), window)
        if response > best[1]:
            T = np.array([[1, 0, -dx], [0, 1, -dy], [0, 0, 1.0]])
            Hw = T @ Hs
            H = np.linalg.inv(S) @ Hw @ F
            best = (H / H[2, 2], float(response))
    return best


@dataclass(frozen=True)
class GuideConfig:
    """The guided matcher's own params (the SIFT ones go to :class:`.matcher.FeatureMatcher`)."""

    max_disagreement: float = 0.05
    always_challenge: bool = False
    working_size: int = 320
    min_unconfirmed_agreement: float | None = 0.3
    ecc_max_side: int | None = None
    min_outline_agreement: float | None = 0.15
    seed: int = 0

    @classmethod
    def from_params(cls, p: dict, seed: int = 0) -> GuideConfig:
        return cls(
            p["max_disagreement"],
            p["always_challenge"],
            p["guide_working_size"],
            p["min_unconfirmed_agreement"],
            p["guide_ecc_max_side"],
            p["min_outline_agreement"],
            seed,
        )


#: pyramid levels of the checks' ECC refinement when it stops at ECC's own finest level
CHECK_LEVELS = 3


def check_pyramid(width: int, height: int, max_side: int | None) -> tuple[int, int | None]:
    """``(levels, max_side)`` of the checks' ECC: the pyramid of :data:`CHECK_LEVELS` levels
    that ends at ECC's own finest level (:func:`.ecc.finest_level`), without the levels finer
    than ``max_side`` (None: all of them); at least its coarsest level is kept."""
    if max_side is None:
        return CHECK_LEVELS, None
    dropped = finest_level(width, height, max_side) - finest_level(width, height)
    return max(1, CHECK_LEVELS - max(0, dropped)), max_side


def best_candidate(
    image: np.ndarray,
    reference: np.ndarray,
    candidates: dict,
    width: int,
    height: int,
    admissible=None,
    max_side: int | None = None,
) -> tuple[str, np.ndarray, float] | None:
    """The candidate homography (by name) with the highest ECC correlation over the whole
    image once refined, as ``(name, refined H, correlation)``; None if none converges on the
    plane. ``admissible(name, refined H)``, if given, may refuse a refined candidate.
    ``max_side``: the refinement stops at this long side (:func:`check_pyramid`)."""
    best = None
    h, w = reference.shape[:2]
    levels, max_side = check_pyramid(w, h, max_side)
    for name, H in candidates.items():
        try:
            H_ref, corr = refine_ecc_pyramid(
                image, reference, H, None, levels=levels, max_side=max_side
            )
        except EccFailure:
            continue
        if homography_defect(H_ref, width, height) is not None:
            continue
        if admissible is not None and not admissible(name, H_ref):
            continue
        if best is None or corr > best[2]:
            best = (name, H_ref, corr)
    return best


class _Guidance:
    """The SIFT alignment of one run being checked against the orientation prior, frame by
    frame (:meth:`frame`); :meth:`alignment` is the result."""

    def __init__(
        self,
        capture: Capture,
        reference: np.ndarray,
        ref_orientation,
        alignment: Alignment,
        config: GuideConfig,
    ):
        self.capture, self.reference, self.ref_orientation = capture, reference, ref_orientation
        self.config = config
        self.K = capture.intrinsics().matrix()
        self.diag = math.hypot(capture.width, capture.height)
        self.homographies = dict(alignment.homographies)
        self.dropped = dict(alignment.dropped)
        self.info = {i: dict(v) for i, v in alignment.info.items()}
        self.inliers = dict(alignment.inliers)
        self._rescue_reference: RescueReference | None | bool = None
        self._rescue_lock = threading.Lock()

    def rescue_reference(self) -> RescueReference | None:
        """The reference's flow image, corners and outline sides, made at the first rescue
        (None when the reference cannot be segmented: no outline to check against)."""
        with self._rescue_lock:
            if self._rescue_reference is None:
                mask, _ = reference_segmentation(self.capture.load(self.capture.reference))
                self._rescue_reference = (
                    False if mask is None else RescueReference.of(self.reference, mask)
                )
            return self._rescue_reference or None

    def alignment(self) -> Alignment:
        return Alignment(
            homographies=self.homographies,
            dropped=self.dropped,
            info=self.info,
            inliers=self.inliers,
        )

    def frame(self, i: int) -> str | None:
        """Check frame ``i`` and keep the better candidate; the decision, or None for a frame
        without a usable orientation or image (it keeps its SIFT result)."""
        return self.apply(i, self.check(i))

    def check(self, i: int) -> tuple:
        """Frame ``i``'s check without changing the alignment (so frames can be checked in
        threads): ``(decision, entry updates or None, chosen H or None)``."""
        capture = self.capture
        q = capture.frames[i].orientation
        if q is None:
            return None, None, None
        try:
            H_pred = frame_homography_prior(self.K, q, self.ref_orientation)
        except (ValueError, np.linalg.LinAlgError):
            return None, None, None
        sift_ok = i in self.homographies and i not in self.dropped
        # a frame SIFT aligned has decoded; any other is decoded only when it is challenged
        image = None
        if not sift_ok:
            image, why = capture.try_load_grey(i)
            if image is None:
                return None, None, None
        entry = {}
        disagreement = (
            prediction_disagreement(self.homographies[i], H_pred, capture.width, capture.height)
            if sift_ok
            else None
        )
        entry["prior_disagreement_px"] = None if disagreement is None else round(disagreement, 2)
        doubtful = not sift_ok or disagreement > self.config.max_disagreement * self.diag
        if not doubtful and not self.config.always_challenge:
            return "sift (agrees with the prior)", entry, None
        if image is None:
            image, why = capture.try_load_grey(i)
            if image is None:
                return None, entry, None
        candidates = {}
        if sift_ok:
            candidates["sift"] = self.homographies[i]
        H_corr, response = register_by_correlation(
            image, self.reference, H_pred, working_size=self.config.working_size
        )
        entry["correlation_response"] = round(response, 4)
        if H_corr is not None:
            candidates["prior"] = H_corr
        limit = self.config.max_disagreement * self.diag

        def admissible(name: str, H: np.ndarray) -> bool:
            # The prior's candidate has no support but the prior: once ECC has carried it
            # farther from the prediction than a doubted SIFT fit may be, it has locked onto
            # another stretch of a repeated texture (held-out glazed tiles: 100 px from the
            # prior, 470 px from the truth, whose own distance to the prior was 5 px).
            if name != "prior":
                return True
            drift = prediction_disagreement(H, H_pred, capture.width, capture.height)
            if drift <= limit:
                return True
            entry["prior_candidate_refused"] = (
                f"ECC carried the correlation candidate {drift:.0f} px from the orientation "
                f"prior (max_disagreement {self.config.max_disagreement:g} of the diagonal: "
                f"{limit:.0f} px)"
            )
            return False

        best = best_candidate(
            image,
            self.reference,
            candidates,
            capture.width,
            capture.height,
            admissible,
            self.config.ecc_max_side,
        )
        if best is None:
            if not sift_ok and "prior" in candidates:
                rescued = self.rescue(image, candidates["prior"], limit, entry)
                if rescued is not None:
                    return "flow", entry, rescued
            return self.unconfirmed(image, i, disagreement, entry)
        name, H, corr = best
        entry["guided_choice"] = name
        entry["guided_ecc_correlation"] = round(corr, 5)
        return name, entry, H

    def rescue(self, image: np.ndarray, H_corr: np.ndarray, limit: float, entry: dict):
        """``(H, tracks)`` of a frame SIFT could not align and no ECC candidate converged on,
        from its correlation candidate by flow tracks (:func:`.rescue.rescue_by_flow`), or
        None (why: in ``entry``)."""
        if self.config.min_outline_agreement is None:
            return None
        reference = self.rescue_reference()
        if reference is None:
            entry["flow_rescue"] = "the reference cannot be segmented: no outline to check"
            return None
        H, info, tracks = rescue_by_flow(
            image, reference, H_corr, limit, self.config.min_outline_agreement, self.config.seed
        )
        entry.update(info)
        return None if H is None else (H, tracks)

    def unconfirmed(self, image: np.ndarray, i: int, disagreement, entry: dict) -> tuple:
        """Frame ``i``'s check when no candidate converged: a feature homography that the
        prior doubts is kept only if it aligns the images at all, by the agreement ECC
        optimises over the whole image (:func:`.ecc.ecc_agreement`) of at least
        ``min_unconfirmed_agreement``. The prior is no judge at grazing angles (it disagrees by
        hundreds of pixels with right homographies there, whose agreement is 0.4-0.75), but a
        homography tens of pixels off agrees at 0.1-0.2."""
        limit = self.config.min_unconfirmed_agreement
        if disagreement is None or limit is None:
            return "no candidate converged", entry, None
        (agreement,) = ecc_agreement(image, self.reference, [self.homographies[i]])
        entry["unconfirmed_agreement"] = round(agreement, 4) if math.isfinite(agreement) else None
        if math.isfinite(agreement) and agreement >= limit:
            return "no candidate converged", entry, None
        entry["guided_drop"] = (
            f"the features' homography disagrees with the orientation prior by "
            f"{disagreement:.0f} px, no candidate converged, and it aligns the images with "
            f"agreement {agreement:.2f} (min_unconfirmed_agreement {limit:g})"
        )
        return "unconfirmed: dropped", entry, None

    def apply(self, i: int, checked: tuple) -> str | None:
        """Keep what :meth:`check` found for frame ``i``; its decision."""
        decision, updates, H = checked
        if updates is not None:
            self.info.setdefault(i, {}).update(updates)
            if "guided_drop" in updates:
                self.dropped[i] = updates["guided_drop"]
                self.inliers.pop(i, None)
        if decision == "flow":
            H, tracks = H
            self.homographies[i] = H
            self.inliers[i] = tracks  # what the refinement must stay with
            self.dropped.pop(i, None)
            self.info.setdefault(i, {})["support"] = FLOW_TRACKS
        elif H is not None:
            self.homographies[i] = H
            if decision == "prior":
                # not the features' homography: their inliers no longer vouch for it
                self.inliers.pop(i, None)
                self.dropped.pop(i, None)
                self.info.setdefault(i, {})["support"] = PRIOR_ONLY
        return decision


class GuidedSiftMatcher(SiftMatcher):
    """SIFT + RANSAC verified by the orientation prior, with a correlation-seeded alternative.

    For each frame with an orientation (and a reference with one): the SIFT homography, if
    any, is compared with the prediction (:func:`prediction_disagreement`); when it disagrees
    by more than ``max_disagreement`` (a fraction of the image diagonal) or SIFT failed, the
    prior-plus-correlation homography (:func:`register_by_correlation`) is tried. Candidates are
    refined by ECC on the whole image (the sample's outline is what tells repeated texture
    apart) and the one with the higher correlation wins. When none converges, the SIFT
    homography is kept only if its own agreement reaches ``min_unconfirmed_agreement``
    (:meth:`_Guidance.unconfirmed`); a frame without one is rescued by flow tracks from the
    correlation candidate when the sample's outline agrees to ``min_outline_agreement``
    (:mod:`.rescue`). Frames without orientation keep the plain SIFT result.
    """

    name = "matcher.guided"
    summary = "SIFT + RANSAC verified by the IMU-predicted homography, correlation fallback"
    params = SiftMatcher.params + (
        Param(
            "max_disagreement",
            "float",
            0.05,
            "SIFT homographies farther than this "
            "fraction of the image diagonal from the prediction (up to a similarity) are "
            "challenged by the correlation candidate",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "always_challenge",
            "bool",
            False,
            "try the correlation candidate for every frame, not only doubtful ones",
        ),
        Param(
            "guide_working_size",
            "int",
            320,
            "long side of the correlation search images (never above the frame's)",
            minimum=64,
            maximum=1024,
        ),
        Param(
            "min_unconfirmed_agreement",
            "float",
            0.3,
            "a features' homography the prior doubts and no candidate confirms is dropped "
            "when its agreement (ECC's correlation over the whole image) is below this "
            "(null: keep it)",
            minimum=-1.0,
            maximum=1.0,
            nullable=True,
        ),
        Param(
            "min_outline_agreement",
            "float",
            0.15,
            "a frame SIFT cannot align and no ECC candidate converges on is aligned by "
            "flow tracks from its correlation candidate, kept when the sample's outline "
            "agrees this well under it (gradient NCC along the outline, .rescue); null: no "
            "such rescue",
            minimum=-1.0,
            maximum=1.0,
            nullable=True,
        ),
        Param(
            "guide_ecc_max_side",
            "int",
            None,
            "the checks' ECC refinement (which compares the candidates and replaces the "
            "chosen one's homography) stops at the pyramid level whose long side is at most "
            "this; null: at ECC's own finest level. Faster (the finest level is most of "
            "the checks' cost), but a frame whose later refinement is rejected keeps the "
            "coarser homography (held-out wood in sun at 640: 1.9 px off, docs/best.md)",
            minimum=64,
            maximum=8192,
            nullable=True,
        ),
    )

    def prior_disagreement(self, p: dict, capture: Capture, i: int, H) -> float | None:
        """How far ``H`` (frame ``i``) is from the orientation prior, as a fraction of the
        image diagonal; None without orientations or a homography."""
        q, q_ref = capture.frames[i].orientation, capture.frames[capture.reference].orientation
        if H is None or q is None or q_ref is None:
            return None
        try:
            prior = frame_homography_prior(capture.intrinsics().matrix(), q, q_ref)
        except (ValueError, np.linalg.LinAlgError):
            return None
        distance = prediction_disagreement(H, prior, capture.width, capture.height)
        return distance / math.hypot(capture.width, capture.height)

    def affine_doubt(self, p, capture, i, plain):
        """A usable plain fit is doubted when it disagrees with the orientation prior by more
        than ``max_disagreement``."""
        d = self.prior_disagreement(p, capture, i, plain.H)
        if d is not None and d > p["max_disagreement"]:
            return "plain fit disagrees with the orientation prior"
        return None

    def prefer_affine(self, p, capture, i, plain, affine):
        """As :meth:`.matcher.FeatureMatcher.prefer_affine`, except that between two usable
        fits the one that agrees with the orientation prior wins when the other does not."""
        if affine.reason is None and plain.reason is None:
            limit = p["max_disagreement"]
            d_plain = self.prior_disagreement(p, capture, i, plain.H)
            d_affine = self.prior_disagreement(p, capture, i, affine.H)
            if d_plain is not None and d_affine is not None:
                if (d_affine <= limit) != (d_plain <= limit):
                    return d_affine <= limit
        return super().prefer_affine(p, capture, i, plain, affine)

    def run(self, ctx, capture: Capture, selection: Selection):
        config = GuideConfig.from_params(ctx.params, ctx.stage_seed())
        try:
            alignment = super().run(ctx, capture, selection)["alignment"]
        except StageError:
            alignment = Alignment(homographies={capture.reference: np.eye(3)})
        ref_index = capture.reference
        ref_orientation = capture.frames[ref_index].orientation
        if ref_orientation is None:
            ctx.record["guided"] = "reference has no orientation: plain SIFT"
            ctx.warn(
                "the reference frame has no IMU orientation: plain SIFT, not checked "
                "against the orientation prior",
                code=run_warnings.NO_IMU,
            )
            return {"alignment": alignment}
        # the prior's checks (phase correlation, ECC) read only grey
        guide = _Guidance(capture, capture.load_grey(ref_index), ref_orientation, alignment, config)
        todo = [
            i
            for i in dict.fromkeys(int(i) for i in selection.indices)
            if i != ref_index and 0 <= i < len(capture.frames)
        ]
        decisions = {}
        # frames are checked in threads (OpenCV releases the GIL) and kept in frame order
        # OpenCV's pool off inside: warps give the same bits in every run
        with (
            opencv_single_threaded(),
            ThreadPoolExecutor(max_workers=ecc_threads(len(todo))) as pool,
        ):
            checks = pool.map(guide.check, todo)
            for i, checked in zip(
                todo, ctx.progress(checks, len(todo), f"{ctx.stage_id}: guiding")
            ):
                decision = guide.apply(i, checked)
                if decision is not None:
                    decisions[str(i)] = decision
        ctx.record["guided"] = decisions
        result = guide.alignment()
        if todo and not [
            i for i in result.homographies if i not in result.dropped and i != ref_index
        ]:
            raise StageError(
                f"none of the {len(todo)} selected frames could be aligned to the "
                f"reference, with or without the orientation prior",
                path=capture.yaml_path,
                fix=f"relax {ctx.stage_id}.min_inliers or ratio with --set, or "
                f"check the frames' orientations",
            )
        return {"alignment": result}
