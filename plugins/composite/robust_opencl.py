"""compositor.robust_min_opencl: ``compositor.robust_min`` with its EMG envelope on the device.

The default ``method: emg`` of the robust compositor spends most of its time in
:func:`~difftex.plugins.composite.emg.emg_envelope`: damped Newton iterations over every
(sample, pixel, channel) in float64 numpy, two ``log_ndtr`` per sample and iteration and a
dozen full-stack temporaries. ``kernels/emg.cl`` runs the same iterations with one work item
per 4 (double) or 8 (float) consecutive (pixel, channel) elements as an OpenCL vector (PoCL
does not vectorise a kernel body with loops, so the vector types are what puts erfc, exp and
log on SIMD lanes), reads the samples in place and writes nothing but the result; each
sample's outlier-floor term, constant over the iterations, is computed once into local memory.
The rest of the stage (noise model, low bands, glare scale, split lean, confidence) is the
parent's code, unchanged, which gets the envelope through
:meth:`RobustMinCompositor.emg_envelope_function`.

Arithmetic is double where the device has ``cl_khr_fp64`` (PoCL's CPU device has it): on PoCL
its results are the reference's within 1e-6 linear: the kernel stops a work item's
iterations once every lane's step is below 1e-4 of its noise sd (``STEP_TOL``; about half
the iterations on real captures, 2x faster), where the reference runs them all (speed:
docs/best.md, benchmarks/bench_emg.py).
The double kernel computes the normal CDF from W. J. Cody's rational approximations of erfc /
erfcx (kept scaled, so nothing underflows) instead of SLEEF's erfc, and its outlier weight
without a log, both for speed. Devices without fp64 get the float kernel, whose pixels that
have not converged in their iterations can differ slightly from the reference. Without an
OpenCL device the stage warns once and computes the envelope with the numpy reference, or
fails with exit 2 when ``strict: true`` (see :mod:`difftex.opencl`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from difftex import opencl
from difftex.capture import Capture
from difftex.imaging import round_up
from difftex.stage import StageContext

from .emg import emg_envelope, shared_by_frames
from .robust import RobustMinCompositor

KERNEL_FILE = "emg.cl"
KERNEL_NAME = "emg_envelope"
#: (pixel, channel) elements per work item: the kernel's vector width for double / float
LANES = {True: 4, False: 8}
#: work items per work group (4 to 64 measured alike on PoCL), fewer when the per-sample
#: floor cache would not fit
LOCAL_SIZE = 16
#: at most this fraction of the device's local memory for the floor cache
LOCAL_MEMORY_SHARE = 0.5


def has_fp64(ocl: opencl.OpenCLContext) -> bool:
    """Whether the device computes in double (``cl_khr_fp64``)."""
    return "cl_khr_fp64" in (ocl.device.extensions or "")


def emg_kernel(ocl: opencl.OpenCLContext, use_double: bool):
    """The built ``emg_envelope`` kernel, double or float arithmetic."""
    options = ("-DUSE_DOUBLE",) if use_double else ()
    program = opencl.build_program(ocl, opencl.kernel_source(__package__, KERNEL_FILE), options)
    return opencl.get_kernel(program, KERNEL_NAME)


def emg_envelope_opencl(
    ocl: opencl.OpenCLContext,
    stack: np.ndarray,
    valid: np.ndarray,
    sigma: np.ndarray,
    glare: np.ndarray,
    start: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    outlier_sigma: float = 4.0,
    iterations: int = 12,
    use_double: bool | None = None,
) -> np.ndarray:
    """:func:`~difftex.plugins.composite.emg.emg_envelope` on the device: same arguments
    (plus the context), same model and iterations; (h, w, C) float32.

    Inputs travel as float32 ``stack``/``sigma`` (N, h, w, C; a ``sigma`` broadcast over the
    samples travels as one (h, w, C) map), uint8 ``valid`` (N, h, w),
    float32 ``glare``/``start`` (h, w, C) and ``weights`` (N, h, w); contiguous arrays of those
    types are read in place on a CPU device (no copy). ``use_double``: None = double where the
    device has it (:func:`has_fp64`).
    """
    import pyopencl as cl

    stack = np.ascontiguousarray(stack, np.float32)
    if stack.ndim != 4:
        raise ValueError(f"stack must be (N, h, w, C), got shape {stack.shape}")
    n, h, w, c = stack.shape
    valid = np.ascontiguousarray(valid)
    valid = valid.view(np.uint8) if valid.dtype == bool else (valid != 0).view(np.uint8)
    if valid.shape != (n, h, w):
        raise ValueError(f"valid has shape {valid.shape}, expected {(n, h, w)}")
    sigma = np.broadcast_to(sigma, stack.shape)
    # one sd map broadcast over the samples (every gain 1) travels once, not n times
    sigma_per_sample = not shared_by_frames(sigma)
    sigma = np.ascontiguousarray(sigma if sigma_per_sample else sigma[0], np.float32)
    glare = np.ascontiguousarray(np.broadcast_to(glare, (h, w, c)), np.float32)
    start = np.ascontiguousarray(np.broadcast_to(start, (h, w, c)), np.float32)
    if n == 0 or start.size == 0:
        return start.copy()
    if weights is not None:
        weights = np.ascontiguousarray(np.broadcast_to(weights, (n, h, w)), np.float32)
    if use_double is None:
        use_double = has_fp64(ocl)
    lanes = LANES[bool(use_double)]
    vector_bytes = lanes * (8 if use_double else 4)
    room = int(ocl.device.local_mem_size * LOCAL_MEMORY_SHARE) // (n * vector_bytes)
    if room < 1:
        raise ValueError(f"{n} samples per pixel do not fit the device's local memory")
    local = min(LOCAL_SIZE, room)
    items = (h * w * c + lanes - 1) // lanes
    global_size = round_up(items, local)
    out = np.empty((h, w, c), np.float32)
    buffers = [opencl.input_buffer(ocl, a) for a in (stack, valid, sigma, glare, start)]
    buffers.append(
        opencl.input_buffer(ocl, weights if weights is not None else np.zeros(1, np.float32))
    )
    out_buf = opencl.output_buffer(ocl, out)
    emg_kernel(ocl, bool(use_double))(
        ocl.queue,
        (global_size,),
        (local,),
        *buffers,
        np.int32(weights is not None),
        np.int32(sigma_per_sample),
        np.int32(n),
        np.int32(h * w),
        np.int32(c),
        np.float32(outlier_sigma),
        np.int32(iterations),
        out_buf,
        cl.LocalMemory(local * n * vector_bytes),
    )
    opencl.fetch(ocl, out_buf, out)
    for buf in (*buffers, out_buf):
        buf.release()
    return out


class RobustMinOpenclCompositor(RobustMinCompositor):
    """``compositor.robust_min`` with :func:`emg_envelope_opencl` for ``method: emg``."""

    name = "compositor.robust_min_opencl"
    summary = (
        "noise-aware lower envelope in linear radiance with a confidence map "
        "(compositor.robust_min), its EMG envelope as an OpenCL kernel"
    )
    params = RobustMinCompositor.params + opencl.OPENCL_PARAMS
    version = "3"

    def emg_envelope_function(self, ctx: StageContext, capture: Capture) -> Callable:
        """The device envelope, or after one warning (or StageError with ``strict``) the
        numpy reference."""
        ocl = opencl.context_for_stage(ctx, capture.yaml_path)
        if ocl is None:
            return emg_envelope
        ctx.record["kernel"] = f"{KERNEL_FILE}:{KERNEL_NAME}"
        ctx.record["kernel_precision"] = "double" if has_fp64(ocl) else "float"

        def envelope(
            stack, valid, sigma, glare, start, weights=None, *, outlier_sigma=4.0, iterations=12
        ):
            return emg_envelope_opencl(
                ocl,
                stack,
                valid,
                sigma,
                glare,
                start,
                weights,
                outlier_sigma=outlier_sigma,
                iterations=iterations,
            )

        return envelope


__all__ = ["emg_envelope_opencl", "emg_kernel", "has_fp64", "RobustMinOpenclCompositor"]
