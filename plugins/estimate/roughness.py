"""``estimator.roughness``: a rough specular-roughness *estimate* from how widely the highlight
spreads across the views (``roughness.png``), and its median for material.gltf's
``roughnessFactor``. A heuristic, not a measured BRDF (docs/plugins.md, "estimator.roughness").

Why it works at all: every aligned view samples one surface point under another reflection
direction, and the minimum over the views is the diffuse level ``d``. What a view shows above
``d`` is specular. A smooth, glossy surface reflects the lights in a narrow lobe: a bright
highlight in few views, nothing in the others. A rough surface spreads the same energy over a
wide lobe: a dim sheen in many views. So per texel, over the views that see it, the excess
``e_k = max(y_k - d, 0)`` (linear luma) is *peaky* on a glossy surface and *flat* on a rough
one. The statistic is the lobe's fill factor

    fill = mean_k(e_k) / max_k(e_k)          (0: one view holds it all, 1: every view alike)

which does not depend on the specular strength or the albedo (both scale ``e`` and cancel), nor
on the number of views beyond a few. The roughness-like value is ``fill`` stretched by
``fill_rough`` (the fill at which a texel counts as fully rough): ``clip(fill / fill_rough, 0,
1)``. A texel whose largest excess stays under ``highlight`` x (``d`` + ``floor``) showed no
highlight in any view: its value is 1 (matte, as a material without an estimate is; the share
is in the record as ``no_highlight_fraction``).

What it cannot know: the lights (a large softbox widens a glossy highlight), the trajectory
(views that never pass the mirror direction miss the lobe's peak and flatten it), the lobe
shape (GGX or Beckmann: the value is monotone in roughness for one set-up, not calibrated).
Measured figures are in docs/plugins.md.

Frames: loaded and warped as the compositors do
(:class:`~difftex.plugins.composite.minimum._AlignedFrames`), the reference first, then every
aligned frame whose NCC reaches ``min_ncc`` (0.75, the scorer's threshold): more views than the
scorer keeps for the minimum (its best 20 %) sample the lobe better, and a small misalignment
matters less to a spread than to a minimum. ``min_ncc: null`` takes the scorer's kept frames.
The maps are computed on the reference image, streaming (one frame at a time, no stack), and
reprojected to the texture's size with the texture's quad
(:func:`difftex.plugins.reproject.warp.reproject`, bilinear).

Reference function: :func:`roughness_maps` (numpy).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from difftex.artifacts import Alignment, Image, Quad, Scores
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param, StageConfig
from difftex.plugins.composite.minimum import LUMA_BGR, _AlignedFrames
from difftex.plugins.reproject.warp import checked_quad, reproject
from difftex.stage import Stage
from difftex.transfer import capture_transfer, to_linear

#: default NCC a frame needs to count: the scorer's threshold, not its top 20 % (studio, 12
#: views: 9-12 frames instead of 4, and 1 % of the texels without a highlight instead of 52 %)
MIN_NCC = 0.75
#: fewest views a texel needs for a spread (with fewer its value is the matte default)
MIN_VIEWS = 2


@dataclass(frozen=True)
class RoughnessConfig(StageConfig):
    """``estimator.roughness``'s parameters, typed (see :attr:`RoughnessEstimator.params`)."""

    min_ncc: float | None
    highlight: float
    floor: float
    fill_rough: float


def roughness_maps(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    diffuse: np.ndarray,
    transfer: str,
    config: RoughnessConfig,
) -> dict[str, np.ndarray]:
    """Per reference pixel, from ``frames`` (``(warped, valid)`` pairs, encoded values) and the
    ``diffuse`` image (encoded): ``roughness`` (0..1, float32), ``fill`` (mean / max excess),
    ``peak`` (largest excess over ``d + floor``), ``views`` (frames seeing it) and ``seen``
    (bool: some view showed a highlight). Streams: running sum, max and count only."""
    d = to_linear(diffuse, transfer) @ LUMA_BGR
    total = peak = views = None
    for warped, valid in frames:
        if total is None:
            total = np.zeros(d.shape, np.float64)
            peak = np.zeros(d.shape, np.float32)
            views = np.zeros(d.shape, np.int32)
        excess = np.maximum(to_linear(warped, transfer) @ LUMA_BGR - d, 0.0)
        excess = np.where(valid, excess, 0.0).astype(np.float32)
        total += excess
        np.maximum(peak, excess, out=peak)
        views += valid
    if total is None:
        raise ValueError("roughness_maps needs at least one frame")
    level = d + np.float32(config.floor)
    seen = (peak > config.highlight * level) & (views >= MIN_VIEWS)
    with np.errstate(invalid="ignore", divide="ignore"):
        fill = np.where(seen, total / np.maximum(views, 1) / np.maximum(peak, 1e-12), 0.0)
    fill = fill.astype(np.float32)
    rough = np.where(seen, np.clip(fill / np.float32(config.fill_rough), 0.0, 1.0), 1.0)
    return {
        "roughness": rough.astype(np.float32),
        "fill": fill,
        "peak": (peak / level).astype(np.float32),
        "views": views,
        "seen": seen,
    }


def spread_scores(
    capture: Capture, alignment: Alignment, scores: Scores, min_ncc: float | None
) -> Scores:
    """The scores whose ``kept`` frames the estimate uses: the scorer's (``min_ncc`` None), or
    every aligned frame with an NCC of at least ``min_ncc``, the reference first."""
    if min_ncc is None:
        return scores
    kept = [capture.reference] + [
        i
        for i in sorted(scores.ncc)
        if i != capture.reference
        and i in alignment.homographies
        and i not in alignment.dropped
        and scores.ncc[i] >= min_ncc
    ]
    return Scores(ncc=scores.ncc, kept=kept, dropped=scores.dropped, info=scores.info)


class RoughnessEstimator(Stage):
    """``estimator.roughness``: see the module doc."""

    name = "estimator.roughness"
    summary = "rough 0..1 roughness estimate from the highlight's spread across views (heuristic)"
    inputs = {
        "capture": Capture,
        "alignment": Alignment,
        "scores": Scores,
        "diffuse": Image,
        "quad": Quad,
        "texture": Image,
    }
    outputs = {"roughness": Image}
    products = {"roughness": "roughness.png"}
    params = (
        Param(
            "min_ncc",
            "float",
            MIN_NCC,
            "frames used: every aligned frame whose NCC "
            "reaches this; null = the compositor's (the scorer's kept frames only)",
            minimum=0.0,
            maximum=1.0,
            nullable=True,
        ),
        Param(
            "highlight",
            "float",
            0.1,
            "a texel shows a highlight where some view exceeds "
            "the diffuse level by this fraction of (diffuse + floor), in linear luma",
            minimum=0.001,
            maximum=10.0,
        ),
        Param(
            "floor",
            "float",
            0.02,
            "linear level added to the diffuse level in that test, "
            "so noise on dark texels is not a highlight",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "fill_rough",
            "float",
            0.5,
            "fill factor (mean / max excess over the views) that maps to roughness 1",
            minimum=0.01,
            maximum=1.0,
        ),
    )
    version = "1"

    def run(self, ctx, capture, alignment, scores, diffuse, quad, texture):
        config = RoughnessConfig.from_params(ctx.params)
        corners, _ = checked_quad(ctx.stage_id, capture, quad)
        if texture.pixels.size == 0:
            raise StageError(f"{ctx.stage_id}: the texture is empty", capture.yaml_path)
        frames = _AlignedFrames(
            ctx, capture, alignment, spread_scores(capture, alignment, scores, config.min_ncc)
        )
        maps = roughness_maps(
            frames, diffuse.pixels, capture_transfer(capture.metadata, capture.bit_depth), config
        )
        size = (texture.pixels.shape[1], texture.pixels.shape[0])
        rough = reproject(maps["roughness"], corners, size, "linear")
        fill = reproject(maps["fill"], corners, size, "linear")
        seen = reproject(maps["seen"].astype(np.float32), corners, size, "linear") >= 0.5
        factor = float(np.median(rough))
        ctx.record.update(
            {
                "frames_used": [int(i) for i in frames.used],
                "roughness_factor": round(factor, 4),
                "roughness_mean": round(float(rough.mean()), 4),
                "fill_median": round(float(np.median(fill[seen])), 4) if seen.any() else None,
                "peak_median": round(
                    float(np.median(reproject(maps["peak"], corners, size, "linear")[seen])), 4
                )
                if seen.any()
                else None,
                "no_highlight_fraction": round(float(1.0 - seen.mean()), 4),
            }
        )
        ctx.debug("roughness", np.repeat(rough[..., None], 3, axis=2))
        pixels = np.repeat(np.clip(rough, 0.0, 1.0)[..., None], 3, axis=2).astype(np.float32)
        return {
            "roughness": Image(
                pixels, valid=texture.valid, info={"roughness_factor": factor, "estimate": True}
            )
        }
