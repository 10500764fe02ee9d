"""What a run warns about: a result that was written but should not be trusted blindly.

A run that exits 0 may still have kept its highlights (one frame used), cut the wrong region
(a tiny mask, or one running off the frame) or taken a fallback (no IMU orientation, no
intrinsics). Each such case is a :class:`RunWarning`: a short machine-readable ``code``, a
one-line ``message`` for a person, the ``stage`` that raised it (None: the run itself) and,
optionally, a ``picture`` in OUT that shows it (``debug/glare_left.png``).

Stages warn through ``ctx.warn(message, code=...)`` (:class:`difftex.stage.StageContext`); the
runner keeps their warnings with the stage's cached outputs, so a stage reused from the cache
warns again, then adds the run-level ones it can judge from the report and the run products
alone (:func:`run_level`, :func:`glare_left`). report.json lists them under ``warnings``, the
CLI prints each once (``difftex: warning: ...``) and ``--strict`` turns a run with any into
exit 3, after its outputs are complete.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: a stage's warning without a more specific code
STAGE = "stage"
ONLY_REFERENCE = "only_reference"  # the result is the reference frame: highlights kept
FEW_FRAMES = "few_frames"  # fewer than min_frames frames composited
MASK_TINY = "mask_tiny"  # the sample mask is a sliver of the frame
MASK_BORDER = "mask_touches_border"  # the sample mask runs off the frame
NO_IMU = "no_imu"  # a stage fell back for want of IMU orientations
NO_INTRINSICS = "no_intrinsics"  # orientations used with an assumed field of view
GLARE_LEFT = "glare_left"  # part of the sample may never have been seen glare-free

#: fewer frames than this composited is worth a warning (Pipeline ``min_frames`` overrides):
#: with two frames a highlight that overlaps in both stays, with three a minimum starts to work
DEFAULT_MIN_FRAMES = 3
#: a glare-left share of the sample at or above this is warned about
GLARE_LEFT_SHARE = 0.01
#: the min compositors have no confidence map: a sample pixel whose minimum is still at or
#: above this (any channel, [0, 1]) was clipped in every frame kept, so glare is left there
SATURATED = 0.98
#: glare-left regions thinner than this share of the image's shorter side are left out
GLARE_MIN_WIDTH = 0.01
#: where the glare-left picture goes in OUT (a debug picture, like the stages')
GLARE_PICTURE = "debug/glare_left.png"


@dataclass(frozen=True)
class RunWarning:
    """One warning of a run (see the module docstring)."""

    code: str
    message: str
    stage: str | None = None
    picture: str | None = None

    def line(self) -> str:
        """The console line after ``difftex: warning: ``."""
        return f"{self.stage}: {self.message}" if self.stage else self.message

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {"code": self.code, "message": self.message, "stage": self.stage}
        if self.picture:
            data["picture"] = self.picture
        return data

    @classmethod
    def from_json(cls, data: Any, stage: str | None = None) -> RunWarning:
        """From :meth:`to_json`, or from a plain message (a cache entry of an older difftex)."""
        if isinstance(data, str):
            return cls(STAGE, data, stage)
        return cls(
            str(data.get("code") or STAGE),
            str(data.get("message", "")),
            data.get("stage", stage),
            data.get("picture") or None,
        )


def unique(warnings: list[RunWarning]) -> list[RunWarning]:
    """``warnings`` in order, each (code, message, stage) once."""
    seen, out = set(), []
    for w in warnings:
        key = (w.code, w.message, w.stage)
        if key not in seen:
            seen.add(key)
            out.append(w)
    return out


def run_level(report: dict, capture, min_frames: int = DEFAULT_MIN_FRAMES) -> list[RunWarning]:
    """The warnings the framework judges from the report and the capture: only the reference
    used, fewer than ``min_frames`` frames used, orientations without intrinsics."""
    out = []
    frames = report.get("frames", {})
    used = list(frames.get("used", []))
    total = frames.get("total", len(used))
    if len(used) <= 1:
        which = f"frame {used[0]}" if used else "no frame"
        out.append(
            RunWarning(
                ONLY_REFERENCE,
                f"only {which} of {total} used: the result is a "
                f"single photo and keeps its highlights (see frames.dropped for "
                f"why the others were left out)",
            )
        )
    elif len(used) < min_frames:
        out.append(
            RunWarning(
                FEW_FRAMES,
                f"only {len(used)} of {total} frames used (fewer than "
                f"{min_frames}): highlights seen in all of them stay",
            )
        )
    oriented = any(f.orientation is not None for f in capture.frames)
    if oriented and getattr(capture, "camera", None) is None:
        out.append(
            RunWarning(
                NO_INTRINSICS,
                "the capture gives no camera intrinsics: the "
                "orientation-based steps assumed a default field of view",
            )
        )
    return out


def glare_left(
    capture, chosen: dict, products
) -> tuple[RunWarning | None, np.ndarray | None, dict]:
    """Whether glare is left on the sample, from the run products; (warning or None, picture
    (uint8 BGR, reference space) or None, figures for report.json).

    The sample is the fitted quad (the ``corners`` product), else the diffuse image's valid
    area. With a ``confidence.png`` product (the robust compositors: per pixel the share of
    the used frames that agree on the value), a pixel is glare-left where fewer than
    ``min(min_support, frames used)`` frames agree: no two frames saw it at the same lowest
    value, so it may never have been seen without a highlight (the compositor's
    ``unconfirmed``). Without one (the min compositors), an estimate: the pixel's result is
    still near saturation (:data:`SATURATED`), so every frame kept recorded a clipped highlight
    there. Either mask is opened by a square of :data:`GLARE_MIN_WIDTH` of the image's shorter
    side first: lines of disagreement that thin are edges the alignment did not match to the
    pixel, not glare (on the sample without IMU: 5.1 % of the quad before, 0 after; the glare a
    minimum leaves is a blob). Warned at :data:`GLARE_LEFT_SHARE` of the sample or more."""
    from .artifacts import Image, Quad
    from .metrics import quad_mask

    diffuse = chosen.get(products.DIFFUSE)
    if not isinstance(diffuse, Image):
        return None, None, {}
    pixels = np.asarray(diffuse.pixels, dtype=np.float32)
    shape = pixels.shape[:2]
    quad = chosen.get(products.CORNERS)
    sample = (
        quad_mask(shape, quad.corners) if isinstance(quad, Quad) else np.ones(shape, dtype=bool)
    )
    if diffuse.valid is not None and np.shape(diffuse.valid) == shape:
        sample &= np.asarray(diffuse.valid, dtype=bool)
    if not sample.any():
        return None, None, {}
    confidence = chosen.get(products.CONFIDENCE)
    if isinstance(confidence, Image) and np.shape(confidence.pixels)[:2] == shape:
        conf = np.asarray(confidence.pixels, dtype=np.float32)
        conf = conf.mean(axis=2) if conf.ndim == 3 else conf
        n = max(1, int(confidence.info.get("frames_used", 1)))
        need = min(int(confidence.info.get("min_support", 2)), n)
        glare = sample & (np.rint(conf * n) < need)
        method = f"confidence: fewer than {need} of {n} frames agree"
    else:
        peak = pixels.max(axis=2) if pixels.ndim == 3 else pixels
        glare = sample & (peak >= SATURATED)
        method = f"estimate: the result is still at {SATURATED:g} of full scale or above"
    glare = _without_thin_lines(glare)
    share = float(glare.sum()) / float(sample.sum())
    figures = {"share": round(share, 5), "method": method}
    if share < GLARE_LEFT_SHARE:
        return None, None, figures
    warning = RunWarning(
        GLARE_LEFT,
        f"{share:.1%} of the sample may never have been seen "
        f"without a highlight ({method}); take more photos from other angles",
        picture=GLARE_PICTURE,
    )
    return warning, glare_picture(pixels, sample, glare), figures


def _without_thin_lines(mask: np.ndarray) -> np.ndarray:
    """``mask`` opened by a square of :data:`GLARE_MIN_WIDTH` of the shorter side (odd, >= 3)."""
    import cv2

    side = max(3, int(round(min(mask.shape[:2]) * GLARE_MIN_WIDTH)) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (side, side))
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)


def glare_picture(pixels: np.ndarray, sample: np.ndarray, glare: np.ndarray) -> np.ndarray:
    """The diffuse image dimmed outside the sample, glare-left pixels in red (uint8 BGR)."""
    from .imageio import from_float

    img = np.clip(pixels, 0.0, 1.0)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = from_float(np.ascontiguousarray(img[..., :3], dtype=np.float32), np.uint8)
    img[~sample] = (img[~sample] * 0.35).astype(np.uint8)
    img[glare] = (0, 0, 255)
    return img
