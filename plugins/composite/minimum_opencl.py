"""compositor.min_opencl: the paper's per-pixel minimum as one fused OpenCL kernel.

The reference (``compositor.min``, :func:`difftex.plugins.compositor.min_over_frames`) warps each
frame into a full float image with OpenCV, warps an all-ones image for its coverage, and then
lowers a running minimum. Here one kernel (``kernels/composite_min.cl``) does all three per
reference pixel: it samples the frame through the inverse homography with the same bilinear,
zero-border semantics as ``cv2.warpPerspective`` and updates a running minimum on the device
only where the frame fully covers the sample. Warped frames never exist, frames travel to the
device as stored (8-bit frames are a quarter of the bytes of float ones), and memory is one
frame plus the running buffer whatever the number of frames.

With ``kernel`` other than bilinear (bicubic, lanczos, sharp: see
:mod:`difftex.plugins.composite.resample`) the frames are warped on the host by the same function
``compositor.min`` uses, one at a time, and lowered into the device minimum at the identity; the
minimum itself stays on the device.

Without an OpenCL device the stage runs ``compositor.min`` itself after one warning, or fails
with exit 2 when ``strict: true`` (see :mod:`difftex.opencl`).
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from difftex import opencl
from difftex.artifacts import Alignment, Image, Scores
from difftex.capture import Capture
from difftex.errors import FrameError
from difftex.geometry import resize_transform, warp_to_reference
from difftex.imageio import to_float
from difftex.imaging import round_up
from difftex.plugins.composite.minimum import (
    KERNEL_PARAM,
    SEAM_PARAMS,
    MinCompositor,
    SeamConfig,
    _AlignedFrames,
    composite_record,
    contact_sheet,
    frames_to_use,
    seamless_frames,
)
from difftex.stage import Stage, StageContext

KERNEL_FILE = "composite_min.cl"
#: pixels per work item of min_update (the kernel's float8 lanes)
LANES = 8
#: work-group shape of min_update: 16 x 8 work items, i.e. 128 x 8 pixels
LOCAL_SIZE = (16, 8)
#: stored pixel type -> (OpenCL type, factor to [0, 1]) exactly as imageio.to_float scales
PIXEL_TYPES = {
    np.dtype(np.uint8): ("uchar", np.float32(1 / 255)),
    np.dtype(np.uint16): ("ushort", np.float32(1 / 65535)),
    np.dtype(np.float32): ("float", np.float32(1.0)),
}
THUMB_WIDTH = 200


class FusedMinimum:
    """A running per-pixel, per-channel minimum of frames warped onto a ``width`` x ``height``
    reference, held on the OpenCL device.

    :meth:`add` samples one frame (as stored: uint8, uint16 or float32 BGR) through its
    homography (frame -> reference) into the minimum; :meth:`result` gives ``(image, valid)``
    with the contract of :func:`~difftex.plugins.compositor.composite_min`. Device memory: the
    last frame as stored plus 16 bytes per reference pixel, independent of the frame count
    (and, in :meth:`result`, 13 bytes per pixel for the output).
    """

    def __init__(self, ocl: opencl.OpenCLContext, width: int, height: int):
        import pyopencl as cl

        self.ocl = ocl
        self.width, self.height = int(width), int(height)
        self.padded_width = round_up(self.width, LANES)
        self.frames = 0
        self._pending = None
        size = 16 * self.padded_width * self.height
        self._running = cl.Buffer(ocl.context, cl.mem_flags.READ_WRITE, size)
        cl.enqueue_fill_buffer(ocl.queue, self._running, np.float32(np.inf), 0, size)
        self._source = opencl.kernel_source(__package__, KERNEL_FILE)

    def _kernel(self, name: str, dtype: np.dtype):
        cl_type, scale = PIXEL_TYPES[dtype]
        options = (f"-DPIXEL={cl_type}", f"-DSCALE={float(scale).hex()}f")
        return opencl.get_kernel(opencl.build_program(self.ocl, self._source, options), name)

    def add(self, frame: np.ndarray, H) -> None:
        """Lower the minimum by ``frame`` warped with ``H`` (3 x 3, frame -> reference pixels).

        Returns once the work is queued; on a CPU device the kernel reads ``frame`` in place,
        so do not change it before the next :meth:`add` or :meth:`result`.
        """
        import pyopencl as cl

        frame = np.asarray(frame)
        if frame.dtype not in PIXEL_TYPES:
            frame = to_float(frame)
        frame = np.ascontiguousarray(frame)
        fh, fw = frame.shape[:2]
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"expected an H x W x 3 frame, got shape {frame.shape}")
        self._wait_previous()
        # on a CPU device the kernel reads the frame in place; it stays referenced until the
        # kernel is done (next add or result), so decoding the next frame overlaps the kernel
        frame_buf = opencl.input_buffer(self.ocl, frame)
        m = np.zeros(16, dtype=np.float32)
        m[:9] = np.linalg.inv(np.asarray(H, dtype=np.float64)).ravel()
        kernel = self._kernel("min_update", frame.dtype)
        event = kernel(
            self.ocl.queue,
            (
                round_up(self.padded_width // LANES, LOCAL_SIZE[0]),
                round_up(self.height, LOCAL_SIZE[1]),
            ),
            LOCAL_SIZE,
            frame_buf,
            np.int32(fw),
            np.int32(fh),
            m.view(cl.cltypes.float16)[0],
            self._running,
            np.int32(self.padded_width),
            np.int32(self.height),
        )
        self._pending = (event, frame_buf, frame)
        self.frames += 1

    def _wait_previous(self) -> None:
        if self._pending is not None:
            event, frame_buf, _ = self._pending
            event.wait()
            frame_buf.release()
            self._pending = None

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """``(image, valid)``: the minimum (float32 BGR, 0 where no frame covered the pixel) and
        the bool mask of pixels some frame covered. Frees the device buffers."""
        if self.frames == 0:
            raise ValueError("FusedMinimum needs at least one frame")
        self._wait_previous()
        image = np.empty((self.height, self.width, 3), dtype=np.float32)
        valid = np.empty((self.height, self.width), dtype=np.uint8)
        out = opencl.output_buffer(self.ocl, image)
        covered = opencl.output_buffer(self.ocl, valid)
        finish = self._kernel("min_finish", np.dtype(np.uint8))
        finish(
            self.ocl.queue,
            (round_up(self.width, 32), round_up(self.height, 4)),
            (32, 4),
            self._running,
            np.int32(self.padded_width),
            np.int32(self.width),
            np.int32(self.height),
            out,
            covered,
        )
        opencl.fetch(self.ocl, out, image)
        opencl.fetch(self.ocl, covered, valid)
        covered.release()
        out.release()
        self._running.release()
        return image, valid.view(bool)


def min_over_frames_opencl(
    ocl: opencl.OpenCLContext,
    capture: Capture,
    homographies: dict[int, np.ndarray],
    indices: Iterable[int],
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~difftex.plugins.compositor.min_over_frames` on the device: same arguments (plus
    the context), same result within float rounding; raises :class:`FrameError` for a frame
    that cannot be loaded."""
    acc = FusedMinimum(ocl, capture.width, capture.height)
    for i in indices:
        H = homographies.get(i)
        if H is None:
            if i != capture.reference:
                raise KeyError(f"no homography for frame {i}")
            H = np.eye(3)
        acc.add(capture.load_raw(i), H)
    return acc.result()


def _try_load_raw(capture: Capture, index: int) -> tuple[np.ndarray | None, str | None]:
    """Like ``capture.try_load`` but the pixels as stored (the kernel scales them)."""
    try:
        return capture.load_raw(index), None
    except FrameError as exc:
        capture.unusable[index] = exc.message
        return None, exc.message


def warped_thumbnail(
    image: np.ndarray, H, size: tuple[int, int], width: int = THUMB_WIDTH
) -> np.ndarray:
    """The frame as warped onto the reference, at thumbnail size, for the contact sheet: the
    frame is shrunk first and warped small, so no full-size warp is ever made."""
    ref_w, ref_h = size
    tw = min(width, ref_w)
    th = max(1, round(ref_h * tw / ref_w))
    fh, fw = image.shape[:2]
    ftw, fth = max(1, round(fw * tw / ref_w)), max(1, round(fh * tw / ref_w))
    small = cv2.resize(image, (ftw, fth), interpolation=cv2.INTER_AREA)
    H_small = (
        resize_transform(size, (tw, th))
        @ np.asarray(H, dtype=np.float64)
        @ np.linalg.inv(resize_transform((fw, fh), (ftw, fth)))
    )
    warped, valid = warp_to_reference(small, H_small, (tw, th))
    return np.where(valid[..., None], warped, 0.0).astype(np.float32)


class MinOpenclCompositor(Stage):
    name = "compositor.min_opencl"
    summary = "per-pixel minimum over the aligned frames, fused warp+min OpenCL kernel"
    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}
    params = opencl.OPENCL_PARAMS + SEAM_PARAMS + (KERNEL_PARAM,)
    version = "1"

    def run(self, ctx: StageContext, capture: Capture, alignment: Alignment, scores: Scores):
        ocl = opencl.context_for_stage(ctx, capture.yaml_path)
        if ocl is None:
            return MinCompositor().run(ctx, capture=capture, alignment=alignment, scores=scores)
        seam = SeamConfig.from_params(ctx.params)
        kernel = str(ctx.params.get("kernel", "bilinear"))
        if seam.active or kernel != "bilinear":
            return self._run_prepared(ctx, ocl, capture, alignment, scores, seam, kernel)
        order, skipped = frames_to_use(capture, alignment, scores)
        size = (capture.width, capture.height)
        acc = FusedMinimum(ocl, *size)
        used: list[int] = []
        reference = None
        thumbs: list[tuple[int, np.ndarray]] = []
        for i in ctx.progress(order, len(order), "compositing"):
            if i == capture.reference:
                raw, H = capture.load_raw(i), np.eye(3)
                reference = raw  # as stored: composite_record compares it band by band
            else:
                raw, reason = _try_load_raw(capture, i)
                if raw is None:
                    skipped[i] = reason
                    continue
                H = alignment.homographies[i]
            acc.add(raw, H)
            used.append(i)
            if ctx.debug_enabled:
                thumbs.append((i, warped_thumbnail(to_float(raw), H, size)))
        image, valid = acc.result()
        return self._finish(ctx, image, valid, reference, used, order, skipped, thumbs)

    def _run_prepared(
        self, ctx, ocl, capture, alignment, scores, seam: SeamConfig, kernel: str = "bilinear"
    ):
        """With exposure matching, feathering or a non-bilinear kernel: the frames are warped
        on the host (with ``kernel``, as ``compositor.min`` does) and, with a seam option,
        adjusted by :func:`seamless_frames` (the pre-pass ``compositor.min`` uses), then lowered
        into the device minimum at the identity, where bilinear sampling returns each pixel
        exactly. Uncovered pixels carry the reference's value, which cannot lower the minimum.
        Without a seam option the frames stream (one warped frame on the host at a time)."""
        frames = _AlignedFrames(ctx, capture, alignment, scores, kernel)
        if seam.active:
            prepared, gains = seamless_frames(frames, seam)
        else:
            prepared, gains = frames, None
        acc = FusedMinimum(ocl, capture.width, capture.height)
        base = None
        for warped, valid in prepared:
            if base is None:
                base = warped  # the reference, first
            acc.add(np.where(valid[..., None], warped, base).astype(np.float32), np.eye(3))
        image, valid = acc.result()
        if gains is not None:
            ctx.record["gains_bgr"] = {str(i): g for i, g in zip(frames.used, gains)}
        if kernel != "bilinear":
            ctx.record["warp_kernel"] = kernel
        return self._finish(
            ctx,
            image,
            valid,
            frames.reference,
            frames.used,
            frames.order,
            frames.skipped,
            frames.thumbs,
        )

    def _finish(self, ctx, image, valid, reference, used, order, skipped, thumbs):
        for i, reason in sorted(skipped.items()):
            ctx.warn(f"frame {i} not composited: {reason}")
        if len(used) == 1 and len(order) > 1:
            ctx.warn("only the reference frame could be used: the result keeps its highlights")
        ctx.record.update(composite_record(image, valid, reference, used, skipped))
        ctx.record["kernel"] = f"{KERNEL_FILE}:min_update"
        if ctx.debug_enabled:
            if thumbs:
                ctx.debug("aligned", contact_sheet(thumbs))
            ctx.debug("composite", image)
        info = {"compositor": self.name, "frames_used": list(used)}
        return {"diffuse": Image(pixels=image, valid=valid, info=info)}
