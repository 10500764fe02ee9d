"""The stacks ``compositor.robust_min`` combines: each planned frame warped onto a band of
reference rows in linear radiance, with vignetting and its exposure gain undone.

Memory: the frames are warped onto the reference in bands of rows and stacked as float32;
each band holds about ``TEMPORARIES x frames x width x 3 x 4`` bytes per row, and the band
height is chosen so that this stays under ``memory_mb`` (:func:`band_rows`; a halo of rows
around each band keeps the low bands exact, :func:`band_halo`). With one band every frame is
decoded once; with more, once per band.

Warp kernel (``kernel``): ``bilinear`` is :func:`~difftex.geometry.warp_to_reference` as ever;
``bicubic``, ``lanczos`` and ``sharp`` go through
:func:`~difftex.plugins.composite.resample.warp_image` (prefiltered where a frame minifies, with
the blur levels of the whole reference so that every band blurs alike).
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
from dataclasses import dataclass, field

import numpy as np

from difftex.artifacts import Alignment
from difftex.capture import Capture
from difftex.geometry import warp_to_reference
from difftex.imaging import in_every_channel
from difftex.parallel import map_in_order, opencv_single_threaded

from .exposure import ToneCurve, frame_gain, vignette_at
from .jacobian import inverse_map, warp_resolution_f32
from .noise_model import FrameNoise
from .resample import KERNELS, prefilter_levels, warp_image

#: bytes held per stacked float32 sample value while a band is combined, over its 4: the
#: band's stack, valid and resolution maps (1.4x the stack) and the peak of combining it
#: (emg: 3.9x, by tracemalloc on a 24-frame 960x720 capture), 5.3 in all, and a margin
TEMPORARIES = 6
#: a gain estimate whose per-channel ratio spread (robust sd) exceeds this is not trusted
MAX_GAIN_SPREAD = 0.1
#: rows per band of the vignetting's undoing (:meth:`BandLoader._flatten`)
FLATTEN_BAND_ROWS = 128


#: pixels of the frame kept around the box a band's rows map onto (bilinear reads one more)
SOURCE_MARGIN_PX = 3


class FrameSpill:
    """Each frame as stored (the decoded ``Capture.load_raw`` pixels), written once to an
    anonymous temporary file and read back by rows.

    Why: when the stack does not fit in one band, every band needs rows of every frame, and a
    frame was decoded again for each band: at 5 MP with 25 frames, 192 JPEG decodes for 5
    bands, and with a fixed ``memory_mb`` the bands multiply with the frames, so the decodes
    grew with their square (48 frames: 16 bands, 893 decodes). Reading back a band's rows of
    a stored frame is a copy from the page cache, which the process's memory does not count.
    The file (the frames' stored size: 15 MB a 5 MP 8-bit frame) lies in difftex's cache
    folder (:func:`difftex.cache.default_cache_dir`, on disk where a system's temporary
    folder may be memory), else the system's temporary folder, and is unlinked as it is
    created (``tempfile.TemporaryFile``): nothing is left behind, whatever happens to the
    process. Failing is soft: without a writable folder, or once a write fails (disk full),
    frames are decoded again for each band as before."""

    def __init__(self, directory: str | None = None):
        self._file = tempfile.TemporaryFile(prefix="difftex-frames-", dir=directory)
        self._fd = self._file.fileno()
        self._where: dict[int, tuple[int, tuple, np.dtype]] = {}
        self._end = 0
        self._lock = threading.Lock()
        self.failed: str | None = None

    def put(self, index: int, image: np.ndarray) -> None:
        """Keep ``image`` (frame ``index`` as stored); a second put of the index is ignored."""
        data = np.ascontiguousarray(image)
        with self._lock:
            if index in self._where or self.failed is not None:
                return
            offset, self._end = self._end, self._end + data.nbytes
        try:
            view = memoryview(data).cast("B")
            written = 0
            while written < data.nbytes:
                written += os.pwrite(self._fd, view[written:], offset + written)
        except OSError as exc:
            with self._lock:
                self.failed = f"{type(exc).__name__}: {exc}"
            return
        with self._lock:
            self._where[index] = (offset, data.shape, data.dtype)

    def rows(self, index: int, y0: int = 0, y1: int | None = None) -> np.ndarray | None:
        """Rows [y0, y1) of frame ``index`` as stored (a new array), or None if not kept."""
        with self._lock:
            where = self._where.get(index)
        if where is None:
            return None
        offset, shape, dtype = where
        y1 = shape[0] if y1 is None else y1
        out = np.empty((y1 - y0, *shape[1:]), dtype)
        row_bytes = out.nbytes // max(1, y1 - y0)
        view = memoryview(out).cast("B")
        done = 0
        while done < out.nbytes:
            got = os.preadv(self._fd, [view[done:]], offset + y0 * row_bytes + done)
            if got <= 0:
                return None
            done += got
        return out

    def close(self) -> None:
        self._file.close()

    @classmethod
    def open(cls) -> FrameSpill | None:
        """A spill in difftex's cache folder, else the system's temporary folder; None when
        neither takes a file."""
        from difftex.cache import default_cache_dir

        folder = default_cache_dir() / "spill"
        for directory in (folder, None):
            try:
                if directory is not None:
                    directory.mkdir(parents=True, exist_ok=True)
                return cls(None if directory is None else str(directory))
            except OSError:
                continue
        return None


def warp_rows(
    image: np.ndarray,
    H: np.ndarray,
    r0: int,
    r1: int,
    c0: int,
    c1: int,
    origin: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~difftex.geometry.warp_to_reference` by ``H`` (frame -> reference) onto
    reference rows [r0, r1) and columns [c0, c1) only, of ``image``: the frame, or its crop
    whose top-left pixel is the frame's ``origin`` (x, y)."""
    M = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]]) @ H
    if origin != (0, 0):
        M = M @ np.array([[1.0, 0, origin[0]], [0, 1.0, origin[1]], [0, 0, 1.0]])
    return warp_to_reference(image, M, (c1 - c0, r1 - r0))


def source_rows(
    H: np.ndarray, r0: int, r1: int, c0: int, c1: int, frame_size: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)``: the box of the frame (``frame_size`` = width, height) that the
    reference's rows [r0, r1) and columns [c0, c1) read under ``H`` (frame -> reference),
    :data:`SOURCE_MARGIN_PX` wider; None when part of the box lies beyond the frame plane's
    horizon (the whole frame is read). The rectangle's image under a homography is the convex
    quadrilateral of its corners' images, so their bounding box holds every pixel read."""
    try:
        G = np.linalg.inv(np.asarray(H, np.float64))
    except np.linalg.LinAlgError:
        return None
    corners = np.array(
        [[c0, r0, 1.0], [c1 - 1, r0, 1.0], [c1 - 1, r1 - 1, 1.0], [c0, r1 - 1, 1.0]], np.float64
    )
    q = corners @ G.T
    if np.any(q[:, 2] <= 1e-9):
        return None
    q = q[:, :2] / q[:, 2:]
    if not np.all(np.isfinite(q)):
        return None
    width, height = frame_size
    m = SOURCE_MARGIN_PX
    x0 = int(min(max(0, math.floor(q[:, 0].min()) - m), width))
    y0 = int(min(max(0, math.floor(q[:, 1].min()) - m), height))
    x1 = int(max(min(width, math.ceil(q[:, 0].max()) + 1 + m), x0))
    y1 = int(max(min(height, math.ceil(q[:, 1].max()) + 1 + m), y0))
    return x0, y0, x1, y1


@dataclass
class FramePlan:
    """One frame to composite: homography, per-channel gain, and its decoded linear pixels
    (kept only while the stack fits in one band)."""

    index: int
    H: np.ndarray
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    linear: np.ndarray | None = None


class BandLoader:
    """Warps the planned frames onto bands of reference rows, in linear radiance, vignetting
    and gain undone: the stack a band is combined from."""

    def __init__(
        self,
        capture: Capture,
        plans: list[FramePlan],
        tone: ToneCurve,
        vignetting: float,
        keep_frames: bool,
        reapply_reference_vignette: bool = True,
        kernel: str = "bilinear",
    ):
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, not {kernel!r}")
        self.capture = capture
        self.plans = plans
        self.tone = tone
        self.vignetting = vignetting
        self.keep = keep_frames
        self.reapply = reapply_reference_vignette
        self.kernel = kernel
        self.decodes = 0
        self._count_lock = threading.Lock()
        #: the frames as stored, decoded once, when they are not kept (:class:`FrameSpill`)
        self.spill: FrameSpill | None = None if keep_frames else FrameSpill.open()

    def close(self) -> None:
        """Drop the spilled frames (the loader cannot load frames afterwards)."""
        if self.spill is not None:
            self.spill.close()
            self.spill = None

    def _warp(
        self, image: np.ndarray, plan: FramePlan, r0: int, r1: int, c0: int, c1: int, kernel: str
    ):
        """``image`` (the plan's frame) warped onto reference rows [r0, r1) and columns
        [c0, c1) with ``kernel``."""
        if kernel == "bilinear":
            return warp_rows(image, plan.H, r0, r1, c0, c1)
        cap = self.capture
        shift = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
        levels = prefilter_levels(plan.H, image.shape, (cap.width, cap.height))
        return warp_image(
            image, shift @ plan.H, (c1 - c0, r1 - r0), kernel, prefilter=True, levels=levels
        )

    def _stored(self, plan: FramePlan, y0: int = 0, y1: int | None = None) -> np.ndarray:
        """Rows [y0, y1) of the plan's frame as stored: from the spill when it holds the frame,
        else decoded (and spilled: the whole frame)."""
        if self.spill is not None:
            kept = self.spill.rows(plan.index, y0, y1)
            if kept is not None:
                return kept
        stored = self.capture.load_raw(plan.index)
        with self._count_lock:  # frames are loaded from several threads
            self.decodes += 1
        if self.spill is not None:
            self.spill.put(plan.index, stored)
        return stored[y0:y1]

    def linear(self, plan: FramePlan) -> np.ndarray:
        if plan.linear is not None:
            return plan.linear
        linear = self.tone.decode(self._stored(plan))
        if self.keep:
            plan.linear = linear
        return linear

    def _band_frame(
        self, plan: FramePlan, r0: int, r1: int, c0: int, c1: int, kernel: str | None = None
    ):
        """The plan's frame warped onto reference rows [r0, r1), columns [c0, c1) with
        ``kernel`` (None: the loader's): bilinear from only the frame's rows and columns those
        read (:func:`source_rows`) when frames are not kept (several bands), else from the
        whole frame, decoded once and kept; the same warp of the same pixels either way (the
        crop is an integer shift)."""
        kernel = self.kernel if kernel is None else kernel
        cap = self.capture
        box = None
        if not self.keep and plan.linear is None and kernel == "bilinear":
            box = source_rows(plan.H, r0, r1, c0, c1, (cap.width, cap.height))
        if box is None or box[2] <= box[0] or box[3] <= box[1]:
            return self._warp(self.linear(plan), plan, r0, r1, c0, c1, kernel)
        x0, y0, x1, y1 = box
        linear = self.tone.decode(np.ascontiguousarray(self._stored(plan, y0, y1)[:, x0:x1]))
        return warp_rows(linear, plan.H, r0, r1, c0, c1, origin=(x0, y0))

    def band(self, r0: int, r1: int, c0: int = 0, c1: int | None = None):
        """(stack (N, h, w, 3), valid (N, h, w), resolution (N, h, w)) for rows [r0, r1) and
        columns [c0, c1) (default: every column)."""
        cap = self.capture
        c1 = cap.width if c1 is None else c1
        width, h = c1 - c0, r1 - r0
        n = len(self.plans)
        stack = np.empty((n, h, width, 3), np.float32)
        valid = np.empty((n, h, width), bool)
        resolution = np.empty((n, h, width), np.float32)
        ys, xs = np.mgrid[r0:r1, c0:c1].astype(np.float64)
        v_ref = self._reference_vignette(xs, ys)

        def load(k: int) -> None:
            plan = self.plans[k]
            warped, ok = self._band_frame(plan, r0, r1, c0, c1)
            self._flatten(warped, plan, xs, ys, v_ref)
            stack[k], valid[k] = warped, ok
            resolution[k] = warp_resolution_f32(plan.H, cap.width, (r0, r1), (c0, c1))

        # each frame fills its own slot: decoded and warped in threads, the same stack
        with opencv_single_threaded():
            for _ in map_in_order(load, range(n)):
                pass
        return stack, valid, resolution

    def _reference_vignette(self, xs, ys) -> np.ndarray:
        """The vignetting the stack keeps at reference pixels (xs, ys): the reference's own
        when it is put back, else none (ones)."""
        cap = self.capture
        if self.reapply:
            return vignette_at(xs, ys, cap.width, cap.height, self.vignetting)
        return np.ones(xs.shape, np.float32)

    def _flatten(self, warped, plan: FramePlan, xs, ys, v_ref) -> None:
        """Undo (in place) the frame's vignetting, putting back the reference's ``v_ref``,
        and its exposure gain."""
        cap = self.capture
        if self.vignetting:
            # in bands of rows: the inverse map and its Jacobian are float64 (at 5 MP a whole
            # frame's are 240 MB, held by each thread that loads a frame); elementwise, so the
            # same values
            for r0 in range(0, warped.shape[0], FLATTEN_BAND_ROWS):
                part = slice(r0, r0 + FLATTEN_BAND_ROWS)
                qx, qy, _ = inverse_map(plan.H, xs[part], ys[part])
                v_frame = vignette_at(qx, qy, cap.width, cap.height, self.vignetting)
                warped[part] *= (v_ref[part] / np.maximum(v_frame, 1e-3))[..., None]
        warped /= plan.gain.astype(np.float32)

    def _region_frames(self, r0: int, r1: int, c0: int, c1: int):
        """Each plan with its frame warped bilinearly onto reference rows [r0, r1) and
        columns [c0, c1), flattened: ``(plan, warped, valid)``, one frame at a time."""
        ys, xs = np.mgrid[r0:r1, c0:c1].astype(np.float64)
        v_ref = self._reference_vignette(xs, ys)

        def load(plan: FramePlan):
            # the background's fill is bilinear whatever the envelope's kernel
            warped, ok = self._band_frame(plan, r0, r1, c0, c1, kernel="bilinear")
            self._flatten(warped, plan, xs, ys, v_ref)
            return plan, warped, ok

        # prepared in threads a frame or two ahead, taken in order (the caller accumulates)
        with opencv_single_threaded():
            yield from map_in_order(load, self.plans)

    def low_mean(self, noise: FrameNoise, k: float, skip: tuple[int, int, int, int] | None = None):
        """(value (H, W, 3), agree (H, W), covered (H, W)) over the whole reference but the box
        ``skip`` (x0, y0, x1, y1; None: nothing skipped), which is left 0: per pixel and channel
        the mean of the samples within ``k`` noise sd (``noise``, at the minimum's value) of the
        lowest, in two passes of bilinear warps, one frame at a time (one image held, never a
        stack); ``agree`` counts the samples within in every channel.

        What ``region: sample`` keeps outside the sample's box: where no glare is seen it reads
        as the envelope does (the mean of the samples truncated 4 sd above the lowest of 24
        lies about 0.06 sd below their mean, and has about its noise), so the background keeps
        the level and the noise the segmenter's background model is fitted to; a plain
        minimum there lies ~2 sd below, and the step at the box's edge reads as an outline.
        Per pixel, so the parts around ``skip`` are computed one after another with the same
        values as over the whole image; the box the envelope fills is neither warped nor held
        (at 5 MP a third of the stage's peak memory was this fill's whole-image arrays)."""
        cap = self.capture
        value = np.zeros((cap.height, cap.width, 3), np.float32)
        agree = np.zeros((cap.height, cap.width), np.int32)
        covered = np.zeros((cap.height, cap.width), bool)
        for r0, r1, c0, c1 in around_box(cap.width, cap.height, skip):
            part = (slice(r0, r1), slice(c0, c1))
            value[part], agree[part], covered[part] = self._low_mean_region(
                noise, k, r0, r1, c0, c1
            )
        return value, agree, covered

    def _low_mean_region(self, noise: FrameNoise, k: float, r0: int, r1: int, c0: int, c1: int):
        """:meth:`low_mean` on reference rows [r0, r1) and columns [c0, c1)."""
        shape = (r1 - r0, c1 - c0)
        low = np.full(shape + (3,), np.inf, np.float32)
        covered = np.zeros(shape, bool)
        for _, warped, ok in self._region_frames(r0, r1, c0, c1):  # their own copies: in place
            np.copyto(warped, np.float32(np.inf), where=~ok[..., None])
            np.minimum(low, warped, out=low)
            covered |= ok
        low[~covered] = 0.0
        total = np.zeros_like(low)
        count = np.zeros(low.shape, np.float32)
        agree = np.zeros(covered.shape, np.int32)
        # a frame with the gain of the one before shares its ceiling (every frame, when no
        # gain is estimated): at 5 MP each noise map costs ~0.6 s of powers and clips
        ceiling, ceiling_gain = None, None
        for plan, warped, ok in self._region_frames(r0, r1, c0, c1):
            gain = plan.gain.astype(np.float32)
            if ceiling is None or not np.array_equal(gain, ceiling_gain):
                ceiling = None  # the previous one's memory is free for this one
                sd = np.sqrt(noise.model.variance(gain * low) / (gain * gain)).astype(np.float32)
                ceiling, ceiling_gain = low + np.float32(k) * sd, gain
                del sd
            within = warped <= ceiling
            within &= ok[..., None]
            np.copyto(warped, np.float32(0.0), where=~within)
            total += warped
            count += within
            agree += in_every_channel(within, ok)
        value = np.where(count > 0, total / np.maximum(count, 1.0), low).astype(np.float32)
        return value, agree, covered


def around_box(
    width: int, height: int, box: tuple[int, int, int, int] | None
) -> list[tuple[int, int, int, int]]:
    """``(r0, r1, c0, c1)`` rectangles that cover a ``width`` x ``height`` image but the box
    (x0, y0, x1, y1; None or empty: the whole image, one rectangle): the rows above and below
    it at full width, and its rows left and right of it; empty ones left out."""
    if box is None:
        return [(0, height, 0, width)]
    x0, y0, x1, y1 = (int(v) for v in box)
    x0, x1 = max(0, min(x0, width)), max(0, min(x1, width))
    y0, y1 = max(0, min(y0, height)), max(0, min(y1, height))
    if x1 <= x0 or y1 <= y0:
        return [(0, height, 0, width)]
    parts = [(0, y0, 0, width), (y1, height, 0, width), (y0, y1, 0, x0), (y0, y1, x1, width)]
    return [(r0, r1, c0, c1) for r0, r1, c0, c1 in parts if r1 > r0 and c1 > c0]


def band_rows(height: int, width: int, frames: int, memory_mb: float, halo: int) -> int:
    """Rows per band so the band's stack and temporaries stay under ``memory_mb``."""
    per_row = frames * width * 3 * 4 * TEMPORARIES
    rows = int(memory_mb * 2**20 // max(per_row, 1)) - 2 * halo
    return max(16, min(height, rows))


def band_halo(
    method: str, glare_sigma: float, glare_fine_sigma: float, low_sigma: float, lean_sigma: float
) -> int:
    """Rows read above and below each band so that its low bands (3 sd of the widest Gaussian)
    and, for ``emg``, the split lean's low band (4 sd) are those of the whole image; ``window``
    works per pixel and needs none."""
    if method == "window":
        return 0
    band_sigma = max(glare_sigma, glare_fine_sigma) if method == "emg" else low_sigma
    halo = int(math.ceil(3 * band_sigma)) + 2
    if method == "emg" and lean_sigma > 0:
        halo += int(math.ceil(4 * lean_sigma))
    return halo


def plan_frames(
    capture: Capture,
    alignment: Alignment,
    order: list[int],
    ref_linear: np.ndarray,
    skipped: dict[int, str],
) -> list[FramePlan]:
    """A plan per frame of ``order`` that decodes, the reference with its ``ref_linear`` pixels;
    a frame that does not decode is added to ``skipped`` with its reason."""
    plans: list[FramePlan] = []

    def reason_not_usable(i: int) -> str | None:  # only whether it decodes: in threads
        return None if i == capture.reference else capture.try_load_raw(i)[1]

    for i, reason in zip(order, map_in_order(reason_not_usable, order)):
        if i == capture.reference:
            plans.append(FramePlan(i, np.eye(3), linear=ref_linear))
        elif reason is not None:
            skipped[i] = reason
        else:
            plans.append(FramePlan(i, np.asarray(alignment.homographies[i], np.float64)))
    return plans


def estimate_gains(
    loader: BandLoader,
    plans: list[FramePlan],
    ref_linear: np.ndarray,
    reference_index: int,
    method: str,
    min_correction: float,
) -> dict:
    """Sets each plan's per-channel ``gain`` against the reference where it is trusted and
    large enough to matter; returns the record of every estimate (``exposure: true``).

    A gain whose ratio spread exceeds :data:`MAX_GAIN_SPREAD` is unreliable and one within
    ``min_correction`` of 1 in every channel is as likely bias (glare, blur) as exposure: both
    are recorded and left at 1. With vignetting, both frames are flattened first.
    """
    info: dict = {}
    for plan in plans:
        if plan.index == reference_index:
            continue
        linear = loader.linear(plan)
        if loader.vignetting:
            h, w = linear.shape[:2]
            ys, xs = np.mgrid[0:h, 0:w]
            linear = linear / vignette_at(xs, ys, w, h, loader.vignetting)[..., None]
            reference = ref_linear / vignette_at(xs, ys, w, h, loader.vignetting)[..., None]
        else:
            reference = ref_linear
        estimate = frame_gain(linear, plan.H, reference, method=method)
        entry = estimate.info()
        spread = float(np.nanmean(estimate.spread)) if estimate.spread else float("nan")
        deviation = float(np.max(np.abs(estimate.gain - 1.0)))
        if not np.isfinite(spread) or spread > MAX_GAIN_SPREAD:
            entry["applied"] = f"no: unreliable (ratio spread above {MAX_GAIN_SPREAD:g})"
        elif deviation < min_correction:
            entry["applied"] = f"no: within min_gain_correction {min_correction:g}"
        else:
            plan.gain = estimate.gain
            entry["applied"] = "yes"
        info[str(plan.index)] = entry
    return info


__all__ = [
    "FrameSpill",
    "source_rows",
    "around_box",
    "FramePlan",
    "BandLoader",
    "band_rows",
    "band_halo",
    "plan_frames",
    "estimate_gains",
    "TEMPORARIES",
    "MAX_GAIN_SPREAD",
]
