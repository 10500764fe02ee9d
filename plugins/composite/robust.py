"""``compositor.robust_min``: a noise-, glare- and resolution-aware lower envelope of the aligned
frames, with a confidence map (docs/best.md).

The paper's per-pixel minimum has faults that this stage removes:

- **Noise bias.** The minimum of k noisy samples lies about 1.3 sigma (k = 6) to 1.7 sigma
  (k = 13) below their mean, and keeps a single sample's noise. The default ``method: emg``
  is the per-pixel maximum-likelihood value under ``sample = diffuse + glare + noise`` with
  Gaussian noise (the capture's noise model, :mod:`.noise_model`) and exponential glare >= 0
  (:mod:`.emg`): samples far above the estimate (highlights) pull on it weakly, samples below
  strongly, so where glare is small against the noise the estimate is the mean (no noise
  bias) and where it is large it approaches the lowest samples. ``method: window`` is the
  simpler inverse-variance mean of the samples within ``k`` sigma of the lowest supported
  cluster (:func:`~.envelope.robust_envelope`). ``method: agree`` is the resolution-weighted
  mean of the samples that agree with the lowest within the noise: a window symmetric about
  the estimate (so no lean below the data), seeded by the lowest sample raised by a minimum's
  expected offset, chosen on luminance (:func:`~.agree.combine_agreeing`); ``k`` is its
  half-width (docs/best.md: k 2).
- **The lean's noise.** The default glare prior (``glare_multiplier`` 3) leans towards the
  lowest samples: it takes off part of the smooth glare floor every frame carries, and picks
  each pixel's luckiest noise draw. With ``lean_sigma_px`` > 0 the envelope is also solved
  with the glare as measured (``detail_glare_multiplier``) and only the low band of the
  lean's offset is kept (:func:`~.emg.split_lean`): the floor correction without its noise.
- **Blur from oblique frames.** A frame seen at a grazing angle, warped onto the reference, is
  an enlargement of fewer pixels; a minimum keeps its darker, blurred value on fine texture.
  Each sample is weighted by how well its frame resolves that pixel
  (:func:`~.jacobian.warp_resolution`: the smallest singular value of the Jacobian of the
  warp, frame pixels per reference pixel, capped at 1) to the power ``resolution_power``.
  ``method: two_band`` goes further: low band from the least-glare frames, high band from the
  best-resolved clean frames (:func:`~.envelope.two_band_composite`).
- **Exposure and vignetting.** With ``exposure: true`` each frame's per-channel gain relative
  to the reference is estimated from texture contrast
  (:func:`~.exposure.estimate_contrast_gain`, :func:`~.bands.estimate_gains`) and divided
  out; a vignetting strength in the capture's sensor block is undone per frame.

``kernel`` picks the warp onto the reference (:mod:`.resample`: bilinear as ever, bicubic,
lanczos, sharp). All of it happens in linear radiance: frames are decoded with the tone curve
(sRGB unless the sensor block or a float format says linear), combined band by band within
``memory_mb`` (:mod:`.bands`), and encoded back.

Outputs: ``diffuse`` (encoded like the frames), ``diffuse_flat`` and ``confidence``. With a
vignetting strength in the sensor block, ``diffuse`` carries the reference frame's vignetting
(``vignetting_output: reference``: what the reference camera records, as the truth's
``diffuse_reference``) and ``diffuse_flat`` does not (the flat texture, as ``diffuse_texture``):
wire the reprojector to ``diffuse_flat`` so the texture is flat (best.yaml does); without
vignetting both are the same image. ``confidence``: per pixel the fraction of the
used frames that agree on the diffuse value (``agreeing / frames used``, grey, [0, 1]). A pixel
where fewer than ``min_support`` frames agree is *unconfirmed*: no two frames saw it with the
same (lowest) value, so it may never have been seen without a highlight; the record gives their
fraction (``unconfirmed_fraction``) and the mean confidence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from difftex.artifacts import Alignment, Image, Scores
from difftex.capture import Capture
from difftex.params import Param
from difftex.stage import Stage, StageContext

from .bands import BandLoader, band_rows, estimate_gains, plan_frames
from .combine import (
    RobustConfig,
    composite_bands,
    confidence_record,
    encode_outputs,
    fill_outside_window,
    sensor_vignetting,
)
from .emg import emg_envelope
from .exposure import tone_curve_for
from .low_band_noise import LOW_BAND_ROWS, channel_low_band_scale
from .minimum import KERNEL_PARAM, composite_record, frames_to_use
from .noise_model import FrameNoise, NoiseModel, capture_noise, middle_rows
from .region import EDGE_STRIP_PX, edge_strip, level_offset, sample_window

#: the data noise estimate's rows: those a band of this many MB holds (memory_mb's default until
#: Dec 25; fixed, so that memory_mb, a resource bound, does not change the estimate)
NOISE_MEMORY_MB = 1024.0
#: ``region: sample``: outside the box, the mean of the samples within this many noise sd of the
#: lowest (:meth:`~.bands.BandLoader.low_mean`)
OUTSIDE_K = 4.0


class RobustMinCompositor(Stage):
    """Noise-aware lower envelope with exposure, vignetting and resolution awareness."""

    name = "compositor.robust_min"
    summary = (
        "noise-aware lower envelope in linear radiance (exposure-compensated, "
        "resolution-aware two-band), with a confidence map"
    )
    inputs = {"capture": Capture, "alignment": Alignment, "scores": Scores}
    outputs = {"diffuse": Image, "confidence": Image, "diffuse_flat": Image}
    products = {"diffuse": "diffuse.png", "confidence": "confidence.png"}
    params = (
        Param(
            "k",
            "float",
            3.0,
            "agreement tolerance in noise sd: a frame agrees with the "
            "value (confidence) within it; window/two_band also average within it (beyond "
            "100 sd every sample agrees)",
            minimum=0.5,
            maximum=100.0,
        ),
        Param(
            "iterations",
            "int",
            2,
            "window/two_band: re-centring passes of the mean (the "
            "window settles in a few; each pass costs a few passes over the whole stack, so "
            "at most 20)",
            minimum=1,
            maximum=20,
        ),
        Param(
            "min_support",
            "int",
            2,
            "pixels where fewer frames agree are unconfirmed; "
            "window/two_band: a lowest value needs this many frames to be trusted (at most "
            "1000: more than a capture has frames)",
            minimum=1,
            maximum=1000,
        ),
        Param(
            "noise",
            "str",
            "auto",
            "noise model: sensor (capture.yaml metadata.sensor), "
            "data (estimated from the frames' spread), auto (sensor when given, the larger "
            "of both for JPEG, data otherwise)",
            choices=("auto", "sensor", "data"),
        ),
        Param(
            "noise_channels",
            "str",
            "shared",
            "the data noise estimate: one model for every channel (shared) or each channel "
            "its own scale (each: JPEG's blue is noisiest; it moves softened outlines and the "
            "corners fitted to them, docs/best.md)",
            choices=("shared", "each"),
        ),
        Param(
            "noise_scale",
            "float",
            1.0,
            "multiply the noise sd by this (at most 100: "
            "beyond, every sample lies within k sd of every other)",
            minimum=0.01,
            maximum=100.0,
        ),
        Param(
            "exposure",
            "bool",
            False,
            "estimate and divide out each frame's per-channel gain "
            "relative to the reference (for captures whose exposure was not locked)",
        ),
        Param(
            "gain_method",
            "str",
            "contrast",
            "how gains are measured: contrast (band-pass "
            "ratio: blind to the smooth glare a coat adds) or ratio (median linear ratio)",
            choices=("contrast", "ratio"),
        ),
        Param(
            "min_gain_correction",
            "float",
            0.06,
            "gains closer to 1 than this in every "
            "channel are not applied (glare, blur and highlight edges bias the estimate by "
            "up to ~5 percent; 1: only gains of 2 or more)",
            minimum=0.0,
            maximum=1.0,
        ),
        Param("vignetting", "bool", True, "undo the vignetting given in metadata.sensor"),
        Param(
            "vignetting_output",
            "str",
            "reference",
            "diffuse with vignetting undone: "
            "reference (re-apply the reference frame's, as diffuse_reference records it) or "
            "none (flat, as diffuse_texture is); diffuse_flat is always flat",
            choices=("reference", "none"),
        ),
        Param(
            "method",
            "str",
            "emg",
            "emg: maximum likelihood under noise plus exponential "
            "glare, samples weighted by resolution; two_band: low band from the least-glare "
            "frames, high band from the best-resolved clean ones; window: mean of the samples "
            "within k sd of the lowest cluster; agree: resolution-weighted mean of the samples "
            "within a symmetric k-sd window of the estimate seeded by the lowest (k 2)",
            choices=("emg", "two_band", "window", "agree"),
        ),
        Param(
            "glare_multiplier",
            "float",
            3.0,
            "emg: scale the glare estimated from the "
            "low bands by this (larger: closer to the minimum; 100 is the minimum's "
            "behaviour)",
            minimum=0.01,
            maximum=100.0,
        ),
        Param(
            "lean_sigma_px",
            "float",
            6.0,
            "emg: keep only the smooth part (Gaussian sd, "
            "reference pixels) of the glare_multiplier lean; the detail comes from the "
            "envelope with detail_glare_multiplier (less noise); 0 = the leaning envelope "
            "alone; at most 24: each band re-reads 4 sd of rows above and below it",
            minimum=0.0,
            maximum=24.0,
        ),
        Param(
            "detail_glare_multiplier",
            "float",
            1.0,
            "emg with lean_sigma_px > 0: glare multiplier of the envelope that gives the detail",
            minimum=0.01,
            maximum=100.0,
        ),
        Param(
            "noise_excess_weight",
            "float",
            1.0,
            "emg: how much of the spread that noise "
            "alone gives the low bands is taken off the glare estimate (0..1; below 1 the "
            "leftover noise reads as glare and the envelope leans further)",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "glare_sigma_px",
            "float",
            8.0,
            "emg: Gaussian sd of the bands the glare scale is "
            "measured on, reference pixels (coarse: an oblique frame's blur and residual "
            "misalignment of fine texture must not read as glare; at most 16: each band "
            "re-reads 3 sd of rows above and below it)",
            minimum=0.3,
            maximum=16.0,
        ),
        Param(
            "glare_fine_sigma_px",
            "float",
            2.0,
            "emg: the glare scale is also measured on "
            "bands of this sd and the smaller taken per pixel (a wide band spreads compact "
            "highlights); 0 = the wide band alone; at most 16, as glare_sigma_px",
            minimum=0.0,
            maximum=16.0,
        ),
        Param(
            "outlier_sigma",
            "float",
            4.0,
            "emg: samples this many sd below the estimate "
            "count as outliers (seams, dead pixels); at most 100",
            minimum=1.0,
            maximum=100.0,
        ),
        Param(
            "low_sigma_px",
            "float",
            2.0,
            "two_band: Gaussian sd of the low band, reference "
            "pixels (at most 16, as glare_sigma_px)",
            minimum=0.3,
            maximum=16.0,
        ),
        Param(
            "k_low",
            "float",
            1.0,
            "low band: samples within k_low low-band noise sd of "
            "the lowest are averaged (small: take the least-glare frame)",
            minimum=0.1,
            maximum=100.0,
        ),
        Param(
            "glare_tolerance",
            "float",
            0.1,
            "high band: frames whose low band is within "
            "max(k sd, this fraction of the value) of the chosen low band contribute (10: "
            "every frame)",
            minimum=0.0,
            maximum=10.0,
        ),
        Param(
            "glare_extrapolation",
            "float",
            0.0,
            "low band: subtract this times the gap "
            "between the two lowest frames (the glare left in the least-glare frame, "
            "extrapolated to none); 0 = off",
            minimum=0.0,
            maximum=2.0,
        ),
        Param(
            "resolution_power",
            "float",
            2.0,
            "high-band weight = resolution^power "
            "(resolution: frame pixels per reference pixel, at most 1; power at most 10)",
            minimum=0.0,
            maximum=10.0,
        ),
        Param(
            "tone_curve",
            "str",
            "auto",
            "frames' encoding: srgb, linear, or auto (sensor block, else linear for float frames)",
            choices=("auto", "srgb", "linear"),
        ),
        Param(
            "memory_mb",
            "float",
            600.0,
            "memory for the stacked band of frames (16 MB to 64 GB); a resource bound: the "
            "result is the same to float rounding whatever it is (exact band halos, frames "
            "decoded once and read back per band)",
            minimum=16,
            maximum=65536,
        ),
        KERNEL_PARAM,
        Param(
            "region",
            "str",
            "all",
            "where the envelope is solved: all (the whole reference) or sample (the sample's "
            "bounding box in the reference, 24 px margin; the background gets the mean of the "
            "samples within 4 noise sd of the lowest, levelled to the envelope at the box's "
            "edge)",
            choices=("all", "sample"),
        ),
        Param(
            "select_sigma_px",
            "float",
            0.0,
            "agree: Gaussian sd (reference pixels) of the luminance low band on which each "
            "pixel's frames are narrowed to those with about the least smooth glare; 0 = every "
            "frame (at most 16: each band re-reads 3 sd of rows above and below it)",
            minimum=0.0,
            maximum=16.0,
        ),
        Param(
            "select_tolerance",
            "float",
            0.5,
            "agree with select_sigma_px > 0: a frame takes part where its low band is within "
            "this many single-sample noise sd of the least-glare frame's (100: every frame)",
            minimum=0.0,
            maximum=100.0,
        ),
        Param(
            "select_shift_px",
            "float",
            0.5,
            "agree with select_sigma_px > 0: residual misalignment tolerated, px (the low "
            "band's gradient times it is added to the tolerance; at most 4)",
            minimum=0.0,
            maximum=4.0,
        ),
        Param(
            "agree_seed",
            "str",
            "lowest",
            "agree: where the window starts: lowest (the lowest sample raised by the minimum's "
            "expected offset) or median (the median sample; with select_sigma_px > 0)",
            choices=("lowest", "median"),
        ),
        Param(
            "lean_noise",
            "str",
            "keep",
            "emg with lean_sigma_px > 0: the mean shift the noise alone gives the lean "
            "(measured with seeded noise added to the frames' low bands): keep it (it also "
            "takes off part of a sheen every view carries) or take all of it off (the "
            "estimate then sits on the least glare any frame shows, docs/best.md)",
            choices=("keep", "all"),
        ),
        Param(
            "lean_noise_stride",
            "int",
            4,
            "lean_noise all: measure it on every this-many-th pixel and row",
            minimum=1,
            maximum=16,
        ),
    )
    version = "4"

    def run(self, ctx: StageContext, capture: Capture, alignment: Alignment, scores: Scores):
        config = RobustConfig.from_params(ctx.params)
        order, skipped = frames_to_use(capture, alignment, scores)
        tone = tone_curve_for(capture.metadata, capture.bit_depth, config.tone_curve)
        vignetting = sensor_vignetting(capture) if config.vignetting else 0.0
        reference = capture.load(capture.reference)
        ref_linear = tone.to_linear(reference)
        plans = plan_frames(capture, alignment, order, ref_linear, skipped)
        window, window_how, sample = (
            sample_window(reference) if config.region == "sample" else (None, "whole image", None)
        )
        x0, y0, x1, y1 = window or (0, 0, capture.width, capture.height)
        halo = config.halo
        band_width = min(capture.width, x1 + halo) - max(0, x0 - halo)
        rows = band_rows(y1 - y0, band_width, len(plans), config.memory_mb, halo)
        loader = BandLoader(
            capture,
            plans,
            tone,
            vignetting,
            keep_frames=rows >= y1 - y0,
            reapply_reference_vignette=config.vignetting_output == "reference",
            kernel=config.kernel,
        )
        try:  # the loader's spilled frames are dropped however the stage ends
            gains_info = (
                estimate_gains(
                    loader,
                    plans,
                    ref_linear,
                    capture.reference,
                    config.gain_method,
                    config.min_gain_correction,
                )
                if config.exposure
                else {}
            )
            # the data's noise estimate takes one whole-image band's rows, whatever the region, so
            # that region: sample gives region: all's envelope inside the box, and whatever
            # memory_mb, so that a memory bound changes no result
            noise_rows = band_rows(capture.height, capture.width, len(plans), NOISE_MEMORY_MB, halo)
            model = capture_noise(
                capture,
                loader.band,
                tone,
                config.noise,
                config.noise_scale,
                noise_rows,
                ctx.warn,
                chunk_rows=band_rows(
                    capture.height, capture.width, len(plans), config.memory_mb, 0
                ),
                per_channel=config.noise_channels == "each",
            )
            if config.method == "emg" and "data" in model.source:
                model = with_low_band_scale(model, capture, loader.band)
            noise = FrameNoise(model, np.array([pl.gain for pl in plans]))
            envelope = self.emg_envelope_function(ctx, capture) if config.method == "emg" else None
            whole, n_bands = composite_bands(ctx, loader, noise, config, rows, envelope, window)
            offset = None
            if window is not None:
                # the box's inside but for its edge strip is the envelope's: not filled
                inner = (
                    window[0] + EDGE_STRIP_PX,
                    window[1] + EDGE_STRIP_PX,
                    window[2] - EDGE_STRIP_PX,
                    window[3] - EDGE_STRIP_PX,
                )
                fill, agree, covered = loader.low_mean(noise, OUTSIDE_K, inner)
                offset = level_offset(whole.value, fill, covered, edge_strip(window, sample))
                fill_outside_window(whole, window, fill + offset, agree, covered)
            image, flat = encode_outputs(
                tone, whole.value, whole.covered, vignetting, config.vignetting_output
            )
            used = [pl.index for pl in plans]
            for i, reason in sorted(skipped.items()):
                ctx.warn(f"frame {i} not composited: {reason}")
            confidence = np.clip(whole.agree / max(1, len(plans)), 0.0, 1.0).astype(np.float32)
            assessed = np.zeros(whole.covered.shape, bool)
            assessed[y0:y1, x0:x1] = True
            unconfirmed = (
                whole.covered & assessed & (whole.agree < min(config.min_support, len(plans)))
            )
            ctx.record.update(composite_record(image, whole.covered, reference, used, skipped))
            ctx.record.update(
                {
                    "noise_model": model.info(),
                    "gains": gains_info,
                    "vignetting_undone": vignetting,
                    "method": config.method,
                    "warp_kernel": config.kernel,
                    "bands": n_bands,
                    "region": {
                        "how": window_how,
                        "window": list(window) if window else [0, 0, capture.width, capture.height],
                        "fraction": round(
                            (x1 - x0) * (y1 - y0) / (capture.width * capture.height), 4
                        ),
                        "background_offset": None if offset is None else [float(v) for v in offset],
                    },
                    "band_rows": rows,
                    "frame_decodes": loader.decodes,
                    "stack_mb_per_band": round(
                        len(plans)
                        * min(rows + 2 * halo, capture.height)
                        * band_width
                        * 3
                        * 4
                        / 2**20,
                        2,
                    ),
                }
            )
            ctx.record.update(
                confidence_record(whole, confidence, unconfirmed, config.method, assessed)
            )
            self.debug_pictures(ctx, image, confidence, unconfirmed)
            return self.output_images(
                image, flat, whole.covered, confidence, used, vignetting, config
            )
        finally:
            loader.close()

    def debug_pictures(
        self, ctx: StageContext, image: np.ndarray, confidence: np.ndarray, unconfirmed: np.ndarray
    ) -> None:
        """The composite and the confidence (grey, unconfirmed pixels red)."""
        if not ctx.debug_enabled:
            return
        ctx.debug("composite", image)
        picture = np.repeat(confidence[..., None], 3, axis=2)
        picture[unconfirmed] = (0.0, 0.0, 1.0)
        ctx.debug("confidence", picture)

    def output_images(
        self,
        image: np.ndarray,
        flat: np.ndarray,
        covered: np.ndarray,
        confidence: np.ndarray,
        used: list[int],
        vignetting: float,
        config: RobustConfig,
    ) -> dict:
        """The stage's three outputs, each ``info`` naming the vignetting it carries."""
        info = {"compositor": self.name, "frames_used": used}
        conf_image = Image(
            pixels=np.repeat(confidence[..., None], 3, axis=2),
            valid=covered,
            info={"frames_used": len(used), "min_support": config.min_support},
        )
        flat_info = dict(info, vignetting="none" if vignetting else "none given")
        info["vignetting"] = (
            "reference"
            if vignetting and config.vignetting_output == "reference"
            else flat_info["vignetting"]
        )
        return {
            "diffuse": Image(pixels=image, valid=covered, info=info),
            "diffuse_flat": Image(pixels=flat, valid=covered, info=flat_info),
            "confidence": conf_image,
        }

    def emg_envelope_function(self, ctx: StageContext, capture: Capture) -> Callable:
        """The solver of ``method: emg``'s envelope, asked once per run: :func:`emg_envelope`
        (a subclass returns a faster one with the same signature and results)."""
        return emg_envelope


def with_low_band_scale(model: NoiseModel, capture: Capture, sample_band) -> NoiseModel:
    """``model`` with the channels' low-band noise ratio measured on the middle
    :data:`~.low_band_noise.LOW_BAND_ROWS` rows (:func:`~.low_band_noise.channel_low_band_scale`;
    a fixed block, so no memory bound changes it); unchanged where it cannot be measured.
    Only where the noise is read from the data (JPEG, or no sensor block): a sensor's own
    noise is the same in every channel."""
    stack, valid, _ = sample_band(*middle_rows(capture.height, LOW_BAND_ROWS))
    scale = channel_low_band_scale(stack, valid)
    return model if scale is None else replace(model, low_band_scale=scale)
