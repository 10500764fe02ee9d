"""reprojector.opencl: the fitted quad resampled into the texture by one OpenCL kernel.

The reference (``reprojector.warp``, :func:`difftex.plugins.reprojector.reproject`) renders the
texture at ``s`` times its size with ``cv2.warpPerspective`` (``s`` = the largest minification
over the quad, rounded up) and box-reduces it with INTER_AREA. The kernel
(``kernels/reproject.cl``) computes the same average of ``s x s`` perspective-correct samples per
texel, with the same interpolation (linear, cubic or Lanczos-4 as OpenCV does them), border
replication and clipping, but directly, without the ``s^2``-times larger intermediate. For
Lanczos it also puts the samples where OpenCV's double-precision 1/32-pixel rounding does
(float-float coordinates), so the two agree within a fraction of a level on every texel.

``footprint: texel`` goes further: each texel gets its own sample grid from the Jacobian of the
homography at its centre (the number of image pixels it spans along each texture axis, rounded
up), so texels that magnify are one sample (sharper than the reference, which averages ``s x s``
samples everywhere once any part of the quad minifies), and a texel squeezed along one axis is
not blurred along the other. Parameters and texture size are otherwise those of
``reprojector.warp``, whose functions this module reuses.

Without an OpenCL device the stage runs ``reprojector.warp`` itself after one warning, or fails
with exit 2 when ``strict: true`` (see :mod:`difftex.opencl`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex import opencl
from difftex.artifacts import Image, Quad, jsonable
from difftex.capture import Capture
from difftex.imaging import round_up
from difftex.params import Param
from difftex.plugins.reproject.warp import (
    DEFAULT_MAX_SUPERSAMPLE,
    WarpConfig,
    WarpReprojector,
    check_texture_params,
    checked_quad,
    checked_texture_size,
    supersample_factor,
    texture_record,
    texture_to_reference,
    warn_outside,
)
from difftex.stage import Stage, StageContext

from . import finish

KERNEL_FILE = "reproject.cl"
#: kernel INTERP code of each ``interpolation`` choice of reprojector.warp
INTERP_CODES = {"linear": 0, "cubic": 1, "lanczos": 2}
#: texels per work item (the kernel's float8 lanes) and the work-group shape (128 x 8 texels)
LANES = 8
LOCAL_SIZE = (16, 8)
FOOTPRINTS = ("texture", "texel")


def lanczos4_table() -> np.ndarray:
    """OpenCV's Lanczos-4 weights (32 fractions x 8 taps, float32): ``interpolateLanczos4`` in
    double, normalised in float, as OpenCV tabulates them for INTER_LANCZOS4."""
    s45 = math.sqrt(0.5)
    cs = [(1, 0), (-s45, -s45), (0, 1), (s45, -s45), (-1, 0), (s45, s45), (0, -1), (-s45, s45)]
    table = np.zeros((32, 8), dtype=np.float32)
    for q in range(32):
        x = q / 32
        if x < np.finfo(np.float32).eps:
            table[q, 3] = 1.0
            continue
        y0 = -(x + 3) * math.pi * 0.25
        s0, c0 = math.sin(y0), math.cos(y0)
        coeffs = np.array(
            [
                (a * s0 + b * c0) / ((-(x + 3 - i) * math.pi * 0.25) ** 2)
                for i, (a, b) in enumerate(cs)
            ],
            dtype=np.float32,
        )
        table[q] = coeffs * (np.float32(1) / coeffs.sum(dtype=np.float32))
    return table


def texel_grid(
    corners, size, max_grid: int = DEFAULT_MAX_SUPERSAMPLE, samples: int = 9
) -> tuple[int, int]:
    """The smallest and largest per-texel grid (samples along one texture axis) that
    ``footprint: texel`` uses, on a ``samples x samples`` grid of texels (for the record)."""
    T = texture_to_reference(corners, size)
    w, h = int(size[0]), int(size[1])
    x, y = (
        g.ravel()
        for g in np.meshgrid(np.linspace(0, w - 1, samples), np.linspace(0, h - 1, samples))
    )
    den = T[2, 0] * x + T[2, 1] * y + T[2, 2]
    u = (T[0, 0] * x + T[0, 1] * y + T[0, 2]) / den
    v = (T[1, 0] * x + T[1, 1] * y + T[1, 2]) / den
    span_u = np.hypot(T[0, 0] - u * T[2, 0], T[1, 0] - v * T[2, 0]) / np.abs(den)
    span_v = np.hypot(T[0, 1] - u * T[2, 1], T[1, 1] - v * T[2, 1]) / np.abs(den)
    n = np.clip(np.ceil(np.concatenate([span_u, span_v]) - 1e-3), 1, max_grid)
    return int(n.min()), int(n.max())


def spread_table(table: np.ndarray) -> np.ndarray:
    """``table`` (fractions x taps) with each tap's weight repeated for B, G and R and the row
    padded with zeros to whole float8 chunks: the kernel weighs a contiguous row of BGR taps
    with one vector multiply per chunk."""
    q, taps = table.shape
    row = -(-3 * taps // 8) * 8
    out = np.zeros((q, row), dtype=np.float32)
    out[:, : 3 * taps] = np.repeat(table, 3, axis=1)
    return out


_TABLES: dict = {}


def _kernel_and_table(ocl: opencl.OpenCLContext, interpolation: str):
    """The reproject kernel built for ``interpolation`` and the Lanczos table on the device
    (both made once per device)."""
    import pyopencl as cl

    program = opencl.build_program(
        ocl,
        opencl.kernel_source(__package__, KERNEL_FILE),
        (f"-DINTERP={INTERP_CODES[interpolation]}",),
    )
    table = _TABLES.get(ocl.index)
    if table is None or table.context != ocl.context:
        table = _TABLES[ocl.index] = cl.Buffer(
            ocl.context,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=spread_table(lanczos4_table()),
        )
    return opencl.get_kernel(program, "reproject"), table


def reproject_opencl(
    ocl: opencl.OpenCLContext,
    image: np.ndarray,
    corners,
    size,
    interpolation: str = "cubic",
    max_supersample: int = DEFAULT_MAX_SUPERSAMPLE,
    footprint: str = "texture",
) -> tuple[np.ndarray, np.ndarray]:
    """``(texture, valid)``: the quad ``corners`` of ``image`` (float32 H x W x 3) as a
    ``size = (W, H)`` texture, and the bool mask of texels whose centre lies in the image.

    ``footprint="texture"`` gives :func:`difftex.plugins.reprojector.reproject`'s result (same
    arguments, same supersampling factor); ``"texel"`` sizes each texel's sample grid by its
    own footprint (module doc).
    """
    import pyopencl as cl

    if footprint not in FOOTPRINTS:
        raise ValueError(f"footprint must be one of {FOOTPRINTS}, not {footprint!r}")
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {image.shape}")
    ih, iw = image.shape[:2]
    tw, th = int(size[0]), int(size[1])
    if tw < 1 or th < 1:
        raise ValueError(f"texture size must be positive, got {size}")
    max_grid = max(int(max_supersample), 1)
    grid = supersample_factor(corners, (tw, th), max_grid) if footprint == "texture" else 0
    T = texture_to_reference(corners, (tw, th))
    m = np.zeros(16, dtype=np.float32)
    m[:9] = (T / T[2, 2]).ravel()
    ms_hi, ms_lo = np.zeros(16, dtype=np.float32), np.zeros(16, dtype=np.float32)
    if grid > 0:  # Lanczos maps the supersampled texture's pixels as OpenCV does (kernel doc)
        Ts = texture_to_reference(corners, (tw * grid, th * grid)).ravel()
        ms_hi[:9] = Ts
        ms_lo[:9] = Ts - ms_hi[:9].astype(np.float64)
    if interpolation == "linear" or image.size == 0:
        lo, hi = -np.inf, np.inf
    else:  # the reference clips cubic/Lanczos overshoot to the image's range
        lo, hi = cv2.minMaxLoc(image.reshape(-1))[:2]  # one pass (numpy makes two)
    kernel, table = _kernel_and_table(ocl, interpolation)
    src = opencl.input_buffer(ocl, image)  # read as it is: a row of taps is contiguous BGR
    texture = np.empty((th, tw, 3), dtype=np.float32)
    valid = np.empty((th, tw), dtype=np.uint8)
    dst, inside = opencl.output_buffer(ocl, texture), opencl.output_buffer(ocl, valid)
    groups = (round_up(-(-tw // LANES), LOCAL_SIZE[0]), round_up(th, LOCAL_SIZE[1]))
    kernel(
        ocl.queue,
        groups,
        LOCAL_SIZE,
        src,
        np.int32(iw),
        np.int32(ih),
        m.view(cl.cltypes.float16)[0],
        ms_hi.view(cl.cltypes.float16)[0],
        ms_lo.view(cl.cltypes.float16)[0],
        table,
        np.int32(grid),
        np.int32(max_grid),
        np.float32(lo),
        np.float32(hi),
        dst,
        inside,
        np.int32(tw),
        np.int32(th),
    )
    opencl.fetch(ocl, dst, texture)
    opencl.fetch(ocl, inside, valid)
    for buf in (src, dst, inside):
        buf.release()
    return texture, valid.view(bool)


@dataclass(frozen=True)
class OpenclConfig(WarpConfig):
    """``reprojector.opencl``'s parameters besides the OpenCL device's, typed."""

    footprint: str


class OpenclReprojector(Stage):
    name = "reprojector.opencl"
    summary = (
        "perspective-correct, anti-aliased warp of the fitted quad to a texture, "
        "in one OpenCL kernel"
    )
    inputs = {"capture": Capture, "diffuse": Image, "quad": Quad}
    outputs = {"texture": Image, "tileable": Image}
    products = {"texture": "texture.png", "tileable": "texture_tileable.png"}
    params = (
        WarpReprojector.params
        + (
            Param(
                "footprint",
                "str",
                "texture",
                "anti-aliasing grid: 'texture' = one supersampling factor for the whole texture "
                "(as reprojector.warp), 'texel' = each texel's own footprint (sharper where the "
                "texture magnifies)",
                choices=FOOTPRINTS,
            ),
        )
        + opencl.OPENCL_PARAMS
    )
    version = "3"

    check_params = staticmethod(check_texture_params)

    def run(self, ctx: StageContext, capture: Capture, diffuse: Image, quad: Quad):
        ocl = opencl.context_for_stage(ctx, capture.yaml_path)
        if ocl is None:
            return WarpReprojector().run(ctx, capture=capture, diffuse=diffuse, quad=quad)
        config = OpenclConfig.from_params(ctx.params)
        corners, aspect = checked_quad(ctx.stage_id, capture, quad)
        size = checked_texture_size(ctx.stage_id, capture, corners, aspect, config)
        texture, coverage = reproject_opencl(
            ocl,
            diffuse.pixels,
            corners,
            size,
            config.interpolation,
            config.max_supersample,
            config.footprint,
        )
        s = supersample_factor(corners, size, config.max_supersample)
        record = texture_record(corners, aspect, size, s, coverage)
        record.update(footprint=config.footprint, kernel=f"{KERNEL_FILE}:reproject")
        if config.footprint == "texel":
            record["texel_grid"] = list(texel_grid(corners, size, config.max_supersample))
        ctx.record.update(jsonable(record))
        warn_outside(ctx, coverage)
        ctx.debug("texture", np.clip(texture, 0.0, 1.0))
        return finish.finish(
            Image(
                texture,
                valid=coverage,
                info={"texture_size": list(size), "supersample": s, "footprint": config.footprint},
            ),
            ctx.params,
            aspect,
        )
