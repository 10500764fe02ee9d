"""Compositor stages: combine the kept, aligned frames into the diffuse image.

Why a minimum works (the paper's central idea): on a flat, mostly diffuse sample the specular
highlight moves with the camera while the diffuse colour stays put, so once every frame is warped
onto the reference, each reference pixel has some frame in which it is not lit by the highlight;
the darkest value seen is the diffuse one. The other compositors exist to show what that buys:

- ``compositor.min``        per-pixel, per-channel minimum (the paper's method)
- ``compositor.median``     per-pixel median: the usual robust average, which keeps a highlight
                            wherever it covers half of the frames
- ``compositor.percentile`` per-pixel q-th percentile (q=0 is the minimum, 50 the median): trades
                            highlight removal for less noise bias than the minimum
- ``compositor.luma_min``   the whole colour of the frame with the lowest Rec.709 luminance per
                            pixel, so a pixel's channels always come from one frame
- ``compositor.reference``  the reference frame alone (no compositing): the baseline

Frames used are ``scores.kept``, always with the reference (identity homography) first; a kept
frame without a homography or that cannot be decoded is skipped with its reason in the record.
Every frame is warped with :func:`warp_to_reference` (``cv2.warpPerspective``, INTER_LINEAR,
BORDER_CONSTANT); only pixels fully inside a warped frame count. ``compositor.min`` and
``compositor.min_opencl`` take ``kernel`` (:data:`KERNEL_PARAM`): bicubic, lanczos or sharp warp
through :func:`~difftex.plugins.composite.resample.warp_image` instead (same validity), which
keeps the detail a bilinear sample blurs away; bilinear, the default, is the paper's warp.
``Image.valid`` marks pixels that at least one used frame covers, which with the reference
included is all of them.

The module-level functions (:func:`composite_min`, :func:`min_over_frames`,
:func:`composite_percentile`, :func:`composite_luma_min`) are the numpy/OpenCV references that
fast kernels are parity-tested against.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Alignment, Image, Scores
from difftex.capture import Capture
from difftex.geometry import warp_to_reference
from difftex.imageio import to_float
from difftex.params import Param
from difftex.stage import Stage, StageContext

from .exposure import estimate_gain, linear_to_srgb, srgb_to_linear
from .resample import KERNELS, warp_image

#: Rec.709 luma weights in BGR order, applied to the encoded values as stored
LUMA_BGR = np.array([0.0722, 0.7152, 0.2126], dtype=np.float32)
#: pixels darker than the reference by more than this (8-bit levels, channel mean) count as
#: "highlight removed" in the record
HIGHLIGHT_LEVELS = 10.0
#: rows per band of :func:`composite_record`'s comparison with the reference
RECORD_BAND_ROWS = 128

Frames = Iterable[tuple[np.ndarray, np.ndarray]]


# --------------------------------------------------------------------------- reference functions


def composite_min(frames: Frames) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel, per-channel minimum over ``frames`` (``(warped, valid)`` pairs).

    Streams: holds one running minimum, never the stack. A frame only counts where its ``valid``
    is True, so the black border of a warped frame never darkens the result. Returns
    ``(image, valid)``: ``valid`` = covered by at least one frame; uncovered pixels are 0.
    """
    acc = covered = None
    for warped, valid in frames:
        if acc is None:
            acc = np.full(warped.shape, np.inf, dtype=np.float32)
            covered = np.zeros(warped.shape[:2], dtype=bool)
        np.minimum(acc, warped, out=acc, where=valid[..., None])
        covered |= valid
    if acc is None:
        raise ValueError("composite_min needs at least one frame")
    acc[~covered] = 0.0
    return acc, covered


def min_over_frames(
    capture: Capture, homographies: dict[int, np.ndarray], indices: Iterable[int]
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's diffuse image: minimum over the frames ``indices`` warped to the reference.

    For each index in order: ``capture.load(i)`` (float32 BGR [0, 1]), warp with
    ``warp_to_reference(image, homographies[i], (capture.width, capture.height))``
    (``cv2.warpPerspective``, INTER_LINEAR, BORDER_CONSTANT; identity where ``i`` is the
    reference and has no entry), then a running per-channel minimum over valid pixels
    (:func:`composite_min`). Pixels no frame covers are 0 with ``valid`` False.
    Include the reference in ``indices`` yourself; a frame that cannot be loaded raises.
    This is the function a fused kernel must reproduce.
    """
    size = (capture.width, capture.height)

    def frames():
        for i in indices:
            H = homographies.get(i)
            if H is None:
                if i != capture.reference:
                    raise KeyError(f"no homography for frame {i}")
                H = np.eye(3)
            yield warp_to_reference(capture.load(i), H, size)

    return composite_min(frames())


def _stack(frames: Frames) -> tuple[np.ndarray, np.ndarray]:
    images, valids = [], []
    for warped, valid in frames:
        images.append(np.asarray(warped, dtype=np.float32))
        valids.append(np.asarray(valid, dtype=bool))
    if not images:
        raise ValueError("a compositor needs at least one frame")
    return np.stack(images), np.stack(valids)


def composite_percentile(
    frames: Frames, q: float, rows_per_band: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel, per-channel ``q``-th percentile (0..100) over the valid values of ``frames``.

    Same definition as ``numpy.percentile`` (linear interpolation between the sorted values at
    position ``q/100 * (n-1)``), where ``n`` is the number of frames valid at that pixel; so q=0 is
    exactly :func:`composite_min` and q=50 the median. Stacks the frames (memory N x H x W x 3
    float32) and sorts in bands of rows to bound the temporary memory.
    """
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"q must be in [0, 100], not {q}")
    stack, valid = _stack(frames)
    n_frames, height = stack.shape[:2]
    out = np.zeros(stack.shape[1:], dtype=np.float32)
    count = valid.sum(axis=0)
    covered = count > 0
    for r0 in range(0, height, rows_per_band):
        r1 = min(height, r0 + rows_per_band)
        band = np.where(valid[:, r0:r1, :, None], stack[:, r0:r1], np.float32(np.inf))
        band.sort(axis=0)  # invalid (inf) values sort last
        n = np.maximum(count[r0:r1], 1)
        pos = (q / 100.0) * (n - 1)
        lo = np.floor(pos).astype(np.intp)
        hi = np.minimum(lo + 1, n - 1)
        frac = (pos - lo).astype(np.float32)[..., None]
        below = np.take_along_axis(band, lo[None, ..., None].repeat(3, -1), 0)[0]
        above = np.take_along_axis(band, hi[None, ..., None].repeat(3, -1), 0)[0]
        with np.errstate(invalid="ignore"):  # uncovered pixels are inf - inf; masked below
            # frac == 0 takes "below" exactly, so q=0 is bit-identical to the minimum
            value = np.where(frac > 0, below + frac * (above - below), below)
        out[r0:r1] = np.where(covered[r0:r1, :, None], value, 0.0)
    return out, covered


def composite_median(frames: Frames) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel, per-channel median over valid values (:func:`composite_percentile`, q=50)."""
    return composite_percentile(frames, 50.0)


def luminance(image: np.ndarray) -> np.ndarray:
    """Rec.709 luma of a BGR image, on its encoded values (no linearisation)."""
    return image @ LUMA_BGR


def composite_luma_min(frames: Frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, the whole BGR value of the frame with the lowest Rec.709 luminance.

    Unlike a per-channel minimum this never mixes channels from different frames, so hues stay
    those of a real observation. Ties go to the earlier frame. Streams like
    :func:`composite_min`. Returns ``(image, valid, source)`` where ``source`` is the position
    (in iteration order) of the chosen frame, -1 where no frame covers the pixel.
    """
    out = best = source = None
    for k, (warped, valid) in enumerate(frames):
        if out is None:
            out = np.zeros(warped.shape, dtype=np.float32)
            best = np.full(warped.shape[:2], np.inf, dtype=np.float32)
            source = np.full(warped.shape[:2], -1, dtype=np.int32)
        y = luminance(warped)
        take = valid & (y < best)
        out[take] = warped[take]
        best[take] = y[take]
        source[take] = k
    if out is None:
        raise ValueError("composite_luma_min needs at least one frame")
    return out, source >= 0, source


# --------------------------------------------------------------------------- seams

#: the seam parameters of compositor.min and compositor.min_opencl: both default to
#: the paper's plain minimum
SEAM_PARAMS = (
    Param(
        "exposure",
        "bool",
        False,
        "scale each frame to the reference's exposure first (a "
        "per-channel gain found on the overlap, glare excluded)",
    ),
    Param(
        "feather_px",
        "int",
        0,
        "fade each frame in over this many px from the edge of its "
        "coverage, so no seam shows where it ends (0: hard edge)",
        minimum=0,
        maximum=512,
    ),
)


#: the warp kernel of compositor.min and compositor.min_opencl (plugins/composite/resample.py)
KERNEL_PARAM = Param(
    "kernel",
    "str",
    "bilinear",
    "warp kernel onto the reference: bilinear (the paper's), bicubic, lanczos, or sharp "
    "(Lanczos clamped to the bilinear neighbourhood's range: sharp without ringing)",
    choices=KERNELS,
)


def warp_frame(image: np.ndarray, H, size: tuple[int, int], kernel: str = "bilinear"):
    """``(warped, valid)`` of a frame on the reference with ``kernel``: exactly
    :func:`warp_to_reference` for bilinear, else :func:`warp_image` (prefiltered where the
    frame minifies)."""
    if kernel == "bilinear":
        return warp_to_reference(image, H, size)
    return warp_image(image, H, size, kernel, prefilter=True)


@dataclass(frozen=True)
class SeamConfig:
    """``exposure`` and ``feather_px`` of the min compositors (see :data:`SEAM_PARAMS`)."""

    exposure: bool = False
    feather_px: int = 0

    @classmethod
    def from_params(cls, params: dict) -> SeamConfig:
        return cls(bool(params.get("exposure", False)), int(params.get("feather_px", 0)))

    @property
    def active(self) -> bool:
        return self.exposure or self.feather_px > 0


def feather_weights(valid: np.ndarray, band_px: int) -> np.ndarray:
    """How much a frame counts at each pixel: distance (px) to the nearest pixel it does not
    cover, over ``band_px``, clipped to [0, 1]; 0 outside its coverage. The image border is not
    a coverage edge (the reference ends there too)."""
    if band_px <= 0:
        return valid.astype(np.float32)
    distance = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 5)
    return np.clip(distance / np.float32(band_px), 0.0, 1.0).astype(np.float32)


def seamless_frames(
    frames: Frames, config: SeamConfig
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[list[float]]]:
    """Reference function: the pre-pass that hides seams, on the stack of ``frames`` (the
    reference first); returns the adjusted ``(warped, valid)`` pairs and each frame's BGR gain.

    Exposure: each frame is divided, in linear sRGB, by its per-channel gain against the
    reference (:func:`~difftex.plugins.composite.exposure.estimate_gain`: a trimmed median of
    the log ratio, so glare in either does not count); otherwise the minimum lets the darkest
    exposure win everywhere and steps where that frame ends.

    Feathering: within ``feather_px`` of a frame's coverage edge the result blends, by the
    distance weight ``w`` (:func:`feather_weights`), between the minimum without that frame and
    the minimum with it. ``M`` is the minimum of the frames at full weight (the reference always
    is); the frame's value becomes ``max(v, w v + (1 - w) M)``, whose minimum with ``M`` is
    exactly ``M + w (min(v, M) - M)``. So :func:`composite_min` of the result is the feathered
    minimum, and the fused OpenCL kernel reproduces it from the same pairs.
    """
    stack = [(np.asarray(w, np.float32), np.asarray(v, bool)) for w, v in frames]
    if not stack:
        raise ValueError("a compositor needs at least one frame")
    gains = [[1.0, 1.0, 1.0]]
    if config.exposure:
        ref_linear = srgb_to_linear(stack[0][0])
        for k in range(1, len(stack)):
            warped, valid = stack[k]
            linear = srgb_to_linear(warped)
            gain = estimate_gain(linear, ref_linear, valid).gain
            matched = linear_to_srgb(linear / gain.astype(np.float32))
            stack[k] = (np.where(valid[..., None], matched, 0.0).astype(np.float32), valid)
            gains.append([round(float(g), 5) for g in gain])
    else:
        gains += [[1.0, 1.0, 1.0]] * (len(stack) - 1)
    if config.feather_px > 0:
        weights = [feather_weights(valid, config.feather_px) for _, valid in stack]
        full, _ = composite_min((w, v & (wt >= 1.0)) for (w, v), wt in zip(stack, weights))
        for k, ((warped, valid), wt) in enumerate(zip(stack, weights)):
            if k == 0 or wt[valid].min(initial=1.0) >= 1.0:
                continue
            w = wt[..., None]
            stack[k] = (np.maximum(warped, w * warped + (1.0 - w) * full), valid)
    return stack, gains


# --------------------------------------------------------------------------- stage plumbing


def frames_to_use(
    capture: Capture, alignment: Alignment, scores: Scores
) -> tuple[list[int], dict[int, str]]:
    """The reference first, then ``scores.kept`` in order; kept frames without a homography are
    left out with a reason."""
    ref = capture.reference
    order = [ref]
    skipped: dict[int, str] = {}
    for i in scores.kept:
        if i == ref or i in order:
            continue
        if i not in alignment.homographies:
            skipped[i] = "kept by the scorer but has no homography"
        elif i in alignment.dropped:
            skipped[i] = f"kept by the scorer but dropped by the aligner: {alignment.dropped[i]}"
        else:
            order.append(i)
    return order, skipped


def contact_sheet(thumbs: list[tuple[int, np.ndarray]], columns: int | None = None) -> np.ndarray:
    """Thumbnails in a grid, each labelled with its frame index (a debug picture)."""
    th, tw = thumbs[0][1].shape[:2]
    cols = columns or max(1, math.ceil(math.sqrt(len(thumbs))))
    rows = math.ceil(len(thumbs) / cols)
    pad = 2
    sheet = np.zeros((rows * (th + pad) + pad, cols * (tw + pad) + pad, 3), dtype=np.uint8)
    for k, (index, thumb) in enumerate(thumbs):
        r, c = divmod(k, cols)
        y, x = pad + r * (th + pad), pad + c * (tw + pad)
        tile = np.clip(np.rint(thumb * 255), 0, 255).astype(np.uint8)
        cv2.putText(
            tile, str(index), (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA
        )
        cv2.putText(
            tile,
            str(index),
            (4, 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        sheet[y : y + th, x : x + tw] = tile
    return sheet


class _AlignedFrames:
    """Iterates the frames to use as ``(warped, valid)``, remembering what happened: which frames
    were used or skipped, the reference pixels, and thumbnails for the contact sheet."""

    THUMB_WIDTH = 200

    def __init__(
        self,
        ctx: StageContext,
        capture: Capture,
        alignment: Alignment,
        scores: Scores,
        kernel: str = "bilinear",
    ):
        self.ctx = ctx
        self.kernel = kernel
        self.capture = capture
        self.alignment = alignment
        self.order, self.skipped = frames_to_use(capture, alignment, scores)
        self.used: list[int] = []
        self.reference: np.ndarray | None = None
        self.thumbs: list[tuple[int, np.ndarray]] = []

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        cap = self.capture
        size = (cap.width, cap.height)
        for i in self.ctx.progress(self.order, len(self.order), "compositing"):
            if i == cap.reference:
                image = cap.load(i)  # open_capture already decoded it once: it is usable
                warped, valid = warp_frame(image, np.eye(3), size, self.kernel)
                self.reference = image
            else:
                image, reason = cap.try_load(i)
                if image is None:
                    self.skipped[i] = reason
                    continue
                H = self.alignment.homographies[i]
                warped, valid = warp_frame(image, H, size, self.kernel)
            self.used.append(i)
            if self.ctx.debug_enabled:
                self._thumb(i, warped, valid)
            yield warped, valid

    def _thumb(self, index: int, warped: np.ndarray, valid: np.ndarray) -> None:
        h, w = warped.shape[:2]
        tw = min(self.THUMB_WIDTH, w)
        th = max(1, round(h * tw / w))
        shown = np.where(valid[..., None], warped, 0.0).astype(np.float32)
        self.thumbs.append((index, cv2.resize(shown, (tw, th), interpolation=cv2.INTER_AREA)))


class _FrameCompositor(Stage):
    """Shared run(): iterate aligned frames, combine, record, emit debug pictures."""

    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}

    def combine(self, ctx: StageContext, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def run(self, ctx: StageContext, capture: Capture, alignment: Alignment, scores: Scores):
        kernel = str(ctx.params.get("kernel", "bilinear"))
        frames = _AlignedFrames(ctx, capture, alignment, scores, kernel)
        image, valid = self.combine(ctx, frames)
        if kernel != "bilinear":
            ctx.record["warp_kernel"] = kernel
        for i, reason in sorted(frames.skipped.items()):
            ctx.warn(f"frame {i} not composited: {reason}")
        if len(frames.used) == 1 and len(frames.order) > 1:
            ctx.warn("only the reference frame could be used: the result keeps its highlights")
        ctx.record.update(
            composite_record(image, valid, frames.reference, frames.used, frames.skipped)
        )
        if ctx.debug_enabled:
            if frames.thumbs:
                ctx.debug("aligned", contact_sheet(frames.thumbs))
            ctx.debug("composite", image)
        info = {"compositor": self.name, "frames_used": list(frames.used)}
        return {"diffuse": Image(pixels=image, valid=valid, info=info)}


def composite_record(
    image: np.ndarray,
    valid: np.ndarray,
    reference: np.ndarray | None,
    used: list[int],
    skipped: dict[int, str],
) -> dict:
    """What the compositor did, for report.json: frames, coverage, and how much darker than
    the reference the result is (the highlight it removed), on the 8-bit scale.

    ``reference`` may be the frame as stored (uint8/uint16) or in float; it is compared band
    by band (:data:`RECORD_BAND_ROWS` rows), so no full-size float copy is made."""
    record = {
        "frames_used": [int(i) for i in used],
        "frames_skipped": {str(k): v for k, v in sorted(skipped.items())},
        "coverage_fraction": float(valid.mean()),
    }
    if reference is not None and valid.any():
        total, peak, above, count = 0.0, -math.inf, 0, 0
        for r0 in range(0, image.shape[0], RECORD_BAND_ROWS):
            rows = slice(r0, r0 + RECORD_BAND_ROWS)
            darker = (to_float(reference[rows]) - image[rows]).mean(axis=2)[valid[rows]] * 255.0
            if darker.size:
                total += float(darker.sum(dtype=np.float64))
                peak = max(peak, float(darker.max()))
                above += int((darker > HIGHLIGHT_LEVELS).sum())
                count += darker.size
        record["mean_darkening_levels"] = total / count
        record["max_darkening_levels"] = peak
        record["highlight_removed_fraction"] = above / count
    return record


class MinCompositor(_FrameCompositor):
    name = "compositor.min"
    summary = "per-pixel minimum over the aligned frames (removes moving highlights)"
    params = SEAM_PARAMS + (KERNEL_PARAM,)
    version = "1"

    def combine(self, ctx, frames):
        seam = SeamConfig.from_params(ctx.params)
        if not seam.active:
            return composite_min(frames)
        prepared, gains = seamless_frames(frames, seam)
        ctx.record["gains_bgr"] = {str(i): g for i, g in zip(frames.used, gains)}
        return composite_min(prepared)


class MedianCompositor(_FrameCompositor):
    name = "compositor.median"
    summary = "per-pixel median over the aligned frames (baseline; keeps broad highlights)"
    version = "1"

    def combine(self, ctx, frames):
        return composite_median(frames)


class PercentileCompositor(_FrameCompositor):
    name = "compositor.percentile"
    summary = "per-pixel q-th percentile over the aligned frames (0 = minimum, 50 = median)"
    params = (
        Param(
            "q",
            "float",
            10.0,
            "percentile of each pixel's values over the frames (0 = minimum, 50 = median)",
            minimum=0.0,
            maximum=100.0,
        ),
    )
    version = "1"

    def combine(self, ctx, frames):
        ctx.record["q"] = float(ctx.params["q"])
        return composite_percentile(frames, float(ctx.params["q"]))


class LumaMinCompositor(_FrameCompositor):
    name = "compositor.luma_min"
    summary = "per pixel, the colour of the frame with the lowest luminance (no channel mixing)"
    version = "1"

    def combine(self, ctx, frames):
        image, valid, source = composite_luma_min(frames)
        counts = np.bincount(source[source >= 0].ravel(), minlength=len(frames.used))
        total = max(1, int(counts.sum()))
        ctx.record["pixel_share"] = {str(i): float(c) / total for i, c in zip(frames.used, counts)}
        return image, valid


class ReferenceCompositor(Stage):
    name = "compositor.reference"
    summary = "the reference frame alone, no compositing (baseline)"
    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}
    version = "1"

    def run(self, ctx, capture, alignment, scores):
        image = capture.load(capture.reference)
        valid = np.ones(image.shape[:2], dtype=bool)
        ctx.record.update(
            {
                "frames_used": [int(capture.reference)],
                "frames_skipped": {},
                "coverage_fraction": 1.0,
                "mean_darkening_levels": 0.0,
            }
        )
        if ctx.debug_enabled:
            ctx.debug("composite", image)
        info = {"compositor": self.name, "frames_used": [int(capture.reference)]}
        return {"diffuse": Image(pixels=image, valid=valid, info=info)}


__all__ = [
    "SEAM_PARAMS",
    "KERNEL_PARAM",
    "warp_frame",
    "SeamConfig",
    "feather_weights",
    "seamless_frames",
    "MinCompositor",
    "MedianCompositor",
    "PercentileCompositor",
    "LumaMinCompositor",
    "ReferenceCompositor",
    "composite_min",
    "min_over_frames",
    "composite_percentile",
    "composite_median",
    "composite_luma_min",
    "luminance",
    "frames_to_use",
    "contact_sheet",
    "composite_record",
    "warp_to_reference",
]
