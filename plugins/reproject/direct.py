"""``reprojector.direct``: every frame resampled once, straight into texture space.

Why: the usual chain resamples each texture pixel twice (frame -> reference for the compositor,
then reference -> texture for ``reprojector.warp``), and each bilinear resampling low-passes
the detail. Here the homography texture -> frame is composed once
(``frame -> texture = texture_to_reference(corners, size)^-1 @ H_frame``) and every frame the
compositor would use (the reference, then ``scores.kept``: :func:`frames_to_use`) is warped by
:func:`~difftex.plugins.composite.resample.warp_image` (``kernel``, default ``sharp``: Lanczos
without ringing; prefiltered where the frame minifies onto the texture), then the samples are
combined per texel (``combine``):

- ``min``: per-channel minimum of the encoded values (the paper's compositor, in texture space).
- ``agree``: :func:`~difftex.plugins.composite.agree.combine_agreeing` in linear radiance, each
  sample weighted by its frame's resolution at the texel (frame px per texel along the worst
  direction, at most 1: :func:`~difftex.plugins.composite.jacobian.warp_resolution`), noise
  from the capture's sensor block or else estimated from the samples of the middle band.

The texture follows ``reprojector.warp``'s conventions (size, corners, ``power_of_two``,
``tileable``), its pixels encoded like the frames. Texels no frame covers take the reference's
bilinear sample with its border pixels repeated (as ``reprojector.warp`` does outside the
image) and are False in the texture's ``valid``.

Memory: texture rows are processed in bands (``memory_mb``); a band warps a crop of each frame
covering the band's footprint (plus the kernel's and the prefilter's reach), so only one band's
samples are ever in float. The frames are kept as stored (8/16-bit) between bands when they fit
in ``memory_mb``, else decoded again per band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Alignment, Image, Quad, Scores, jsonable
from difftex.capture import Capture
from difftex.errors import FrameError
from difftex.imageio import to_float
from difftex.params import Param, StageConfig
from difftex.plugins.composite.bands import band_rows
from difftex.plugins.composite.exposure import tone_curve_for
from difftex.plugins.composite.jacobian import warp_resolution
from difftex.plugins.composite.minimum import frames_to_use
from difftex.plugins.composite.noise_model import (
    FrameNoise,
    NoiseModel,
    estimate_noise,
    sensor_noise,
)
from difftex.plugins.composite.resample import KERNELS, prefilter_levels, warp_image
from difftex.stage import Stage

from . import finish
from .warp import (
    TEXTURE_SIZE_PARAMS,
    check_texture_params,
    checked_quad,
    checked_texture_size,
    texture_to_reference,
    warn_outside,
)

COMBINES = ("min", "agree")
#: source pixels read beyond a band's footprint: Lanczos's 4-tap reach, the bilinear clamp's
#: neighbour and rounding (the prefilter's 3 sd are added per frame)
CROP_MARGIN = 6


@dataclass(frozen=True)
class DirectConfig(StageConfig):
    """``reprojector.direct``'s parameters, typed (see :attr:`DirectReprojector.params`)."""

    width: int | None
    height: int | None
    kernel: str
    combine: str
    prefilter: bool
    k: float
    memory_mb: float
    power_of_two: bool


@dataclass
class _Frame:
    index: int
    to_texture: np.ndarray  # frame px -> texture px
    raw: np.ndarray | None  # as stored, kept between bands when they fit
    shape: tuple[int, int]
    levels: tuple[float, ...]


def band_crop(F: np.ndarray, shape, width: int, r0: int, r1: int, margin: int):
    """(x0, y0, x1, y1) of the frame pixels (``shape``) that texture rows [r0, r1) of a
    ``width``-texel texture sample through ``F`` (frame -> texture), widened by ``margin``;
    None when the band sees none of the frame. The whole frame where the band's corners map
    behind the camera (the footprint is then unbounded)."""
    fh, fw = shape[:2]
    G = np.linalg.inv(F)
    corners = np.array(
        [[-0.5, r0 - 0.5, 1], [width - 0.5, r0 - 0.5, 1], [width - 0.5, r1 - 0.5, 1]]
        + [[-0.5, r1 - 0.5, 1]]
    )
    p = corners @ G.T
    if not (np.all(p[:, 2] > 1e-12) or np.all(p[:, 2] < -1e-12)):
        return 0, 0, fw, fh
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    x0 = max(0, int(math.floor(x.min())) - margin)
    y0 = max(0, int(math.floor(y.min())) - margin)
    x1 = min(fw, int(math.ceil(x.max())) + margin + 1)
    y1 = min(fh, int(math.ceil(y.max())) + margin + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _load_raw(capture: Capture, index: int):
    try:
        return capture.load_raw(index), None
    except FrameError as exc:
        capture.unusable[index] = exc.message
        return None, exc.message


class DirectReprojector(Stage):
    """``reprojector.direct``: see the module doc."""

    name = "reprojector.direct"
    summary = "each frame warped once straight into the texture, combined per texel (min/agree)"
    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores, "quad": Quad}
    outputs = {"texture": Image, "tileable": Image}
    products = {"texture": "texture.png", "tileable": "texture_tileable.png"}
    params = (
        TEXTURE_SIZE_PARAMS
        + (
            Param(
                "kernel",
                "str",
                "sharp",
                "warp kernel: sharp (Lanczos clamped to the bilinear neighbourhood: no ringing), "
                "lanczos, bicubic, bilinear",
                choices=KERNELS,
            ),
            Param(
                "combine",
                "str",
                "min",
                "per texel: min (per-channel minimum, the paper's) or agree (resolution-weighted "
                "mean of the samples agreeing with the lowest within the noise)",
                choices=COMBINES,
            ),
            Param(
                "prefilter",
                "bool",
                True,
                "blur a frame first where it minifies onto the texture (against aliasing)",
            ),
            Param(
                "k",
                "float",
                2.0,
                "combine agree: half-width of the agreement window in noise sd",
                minimum=0.5,
                maximum=10.0,
            ),
            Param(
                "memory_mb",
                "float",
                512.0,
                "memory for one band of texture rows' samples (and the frames kept as stored)",
                minimum=16.0,
                maximum=65536.0,
            ),
        )
        + finish.PARAMS
    )
    version = "1"

    check_params = staticmethod(check_texture_params)

    def run(self, ctx, capture: Capture, alignment: Alignment, scores: Scores, quad: Quad):
        config = DirectConfig.from_params(ctx.params)
        corners, aspect = checked_quad(ctx.stage_id, capture, quad)
        size = checked_texture_size(ctx.stage_id, capture, corners, aspect, config)
        width, height = size
        T = texture_to_reference(corners, size)
        T_inv = np.linalg.inv(T)
        order, skipped = frames_to_use(capture, alignment, scores)
        tone = tone_curve_for(capture.metadata, capture.bit_depth)

        frames: list[_Frame] = []
        kept_bytes = 0
        for i in order:
            raw, reason = _load_raw(capture, i)
            if raw is None:
                skipped[i] = reason
                continue
            H = np.eye(3) if i == capture.reference else alignment.homographies[i]
            F = T_inv @ np.asarray(H, np.float64)
            F = F / F[2, 2]
            levels = prefilter_levels(F, raw.shape, size) if config.prefilter else ()
            kept_bytes += raw.nbytes
            frames.append(_Frame(i, F, raw, raw.shape[:2], levels))
        if kept_bytes > config.memory_mb * 2**20 / 2:
            for f in frames[1:]:
                f.raw = None  # decoded again per band
        n = len(frames)
        per_sample = n if config.combine == "agree" else 1
        rows = band_rows(height, width, per_sample, config.memory_mb / 2, 0)
        for i, reason in sorted(skipped.items()):
            ctx.warn(f"frame {i} not used: {reason}")

        noise = None
        if config.combine == "agree":
            noise = self._noise(ctx, capture, tone, frames, config, size, rows)

        texture = np.empty((height, width, 3), np.float32)
        covered = np.zeros((height, width), bool)
        support = np.zeros((height, width), np.int32) if config.combine == "agree" else None
        bands = list(range(0, height, rows))
        for r0 in ctx.progress(bands, len(bands), "resampling"):
            r1 = min(height, r0 + rows)
            if config.combine == "min":
                value, ok = self._band_min(capture, frames, config, width, r0, r1)
            else:
                stack, valid, weights = self._band_samples(
                    capture, frames, config, width, r0, r1, tone
                )
                linear, sup = combine_agreeing(stack, valid, weights, noise, config.k)
                del stack
                value = tone.from_linear(linear)
                ok = sup > 0
                support[r0:r1] = sup
            if not ok.all():
                value = np.where(
                    ok[..., None], value, self._fallback(capture, frames[0], width, r0, r1)
                )
            texture[r0:r1] = value
            covered[r0:r1] = ok

        used = [f.index for f in frames]
        record = {
            "frames_used": used,
            "frames_skipped": {str(k): v for k, v in sorted(skipped.items())},
            "kernel": config.kernel,
            "combine": config.combine,
            "prefilter": config.prefilter,
            "prefilter_sigma_max": {
                str(f.index): round(max(f.levels), 4) for f in frames if f.levels
            },
            "texture_size": [int(width), int(height)],
            "aspect": aspect,
            "bands": len(bands),
            "coverage_fraction": round(float(covered.mean()), 5),
        }
        if support is not None:
            record["support_mean"] = (
                round(float(support[covered].mean()), 3) if covered.any() else 0
            )
            record["noise"] = noise.model.info()
        ctx.record.update(jsonable(record))
        warn_outside(ctx, covered)
        ctx.debug("texture", np.clip(texture, 0.0, 1.0))
        info = {
            "texture_size": [int(width), int(height)],
            "supersample": 1,
            "kernel": config.kernel,
        }
        return finish.finish(Image(texture, valid=covered, info=info), ctx.params, aspect)

    # ----------------------------------------------------------------------- per band

    def _frame_band(self, capture, frame: _Frame, config, width, r0, r1):
        """(warped encoded float32, valid) of one frame on texture rows [r0, r1), or None."""
        reach = CROP_MARGIN + int(math.ceil(3 * max(frame.levels, default=0.0)))
        crop = band_crop(frame.to_texture, frame.shape, width, r0, r1, reach)
        if crop is None:
            return None
        x0, y0, x1, y1 = crop
        raw = frame.raw if frame.raw is not None else capture.load_raw(frame.index)
        source = to_float(raw[y0:y1, x0:x1])
        shift = np.array([[1.0, 0, 0], [0, 1.0, -r0], [0, 0, 1.0]])
        offset = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
        F = shift @ frame.to_texture @ offset
        return warp_image(
            source, F, (width, r1 - r0), config.kernel, config.prefilter, levels=frame.levels
        )

    def _band_min(self, capture, frames, config, width, r0, r1):
        acc = np.full((r1 - r0, width, 3), np.inf, np.float32)
        ok = np.zeros((r1 - r0, width), bool)
        for frame in frames:
            got = self._frame_band(capture, frame, config, width, r0, r1)
            if got is None:
                continue
            warped, valid = got
            np.minimum(acc, warped, out=acc, where=valid[..., None])
            ok |= valid
        acc[~ok] = 0.0
        return acc, ok

    def _band_samples(self, capture, frames, config, width, r0, r1, tone):
        h, n = r1 - r0, len(frames)
        stack = np.zeros((n, h, width, 3), np.float32)
        valid = np.zeros((n, h, width), bool)
        weights = np.zeros((n, h, width), np.float32)
        for k, frame in enumerate(frames):
            got = self._frame_band(capture, frame, config, width, r0, r1)
            if got is None:
                continue
            warped, ok = got
            # interpolated in the encoded values like the min path, then linearised
            stack[k] = np.where(ok[..., None], tone.to_linear(warped), 0.0)
            valid[k] = ok
            weights[k] = np.minimum(warp_resolution(frame.to_texture, width, (r0, r1)), 1.0)
        return stack, valid, weights

    def _fallback(self, capture, reference: _Frame, width, r0, r1):
        """The reference sampled bilinearly on rows [r0, r1), its border pixels repeated."""
        raw = reference.raw if reference.raw is not None else capture.load_raw(reference.index)
        shift = np.array([[1.0, 0, 0], [0, 1.0, -r0], [0, 0, 1.0]])
        out = cv2.warpPerspective(
            to_float(raw),
            shift @ reference.to_texture,
            (width, r1 - r0),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        return out.reshape(r1 - r0, width, 3)

    def _noise(self, ctx, capture, tone, frames, config, size, rows) -> FrameNoise:
        """The capture's sensor noise model, else one estimated from the middle band's
        samples, else 1 level of 8 bits (with a warning)."""
        model = sensor_noise(capture.metadata, capture.bit_depth, tone)
        if model is None:
            width, height = size
            r0 = max(0, height // 2 - rows // 2)
            stack, valid, _ = self._band_samples(
                capture, frames, config, width, r0, min(height, r0 + rows), tone
            )
            model = estimate_noise(stack, valid, tone, capture.bit_depth)
            del stack
        if model is None:
            ctx.warn("too few frames to estimate the noise; assuming 1 level of 8 bits")
            model = NoiseModel(0.0, 0.0, (1 / 255) ** 2, tone, "assumed")
        return FrameNoise(model, np.ones((len(frames), 3)))


def combine_agreeing(stack, valid, weights, noise, k):
    """:func:`difftex.plugins.composite.agree.combine_agreeing` (imported when used)."""
    from difftex.plugins.composite.agree import combine_agreeing as combine

    return combine(stack, valid, weights, noise, k)


__all__ = ["DirectReprojector", "DirectConfig", "band_crop", "COMBINES"]
