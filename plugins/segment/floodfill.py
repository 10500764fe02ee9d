"""Segmenter stage: find the material sample in the diffuse image by flooding the background
from the image border (the paper's flood fill).

The idea: the photographer frames the sample with some table around it, so the pixels near the
image border are mostly background. Their colour model is learnt, and every pixel that looks
like the background *and* is connected to those border pixels is background; what is left is the
sample. Input is the diffuse image (the minimum), which has no highlights to break the fill.

Steps (:func:`segment_floodfill`):

1. **Border samples**: the valid pixels within ``border_width`` of the image edge, in CIE Lab
   (OpenCV's float Lab: L 0..100, a/b about -128..127), after a small median filter that removes
   pixel noise without moving straight edges.
2. **Outlier removal**: where the sample touches or crosses the border (hand-held photos often
   cut it), some border pixels lie on the sample. Mean and standard deviation would be dragged
   towards them, so the background centre is the per-channel **median** and its spread the
   **MAD** (x 1.4826, the normal-consistent scale), both of which tolerate up to half the border
   being sample. Samples more than ``outlier_sigma`` robust deviations from the median in any
   channel are outliers.
3. **Background model**: mean and full covariance of the inliers, refined once by dropping
   inliers whose Mahalanobis distance exceeds ``outlier_sigma``. A full covariance matters for
   textured tables: wood grain varies along a line in Lab (light/dark, more or less saturated),
   so the model accepts the grain's range of colours while staying tight across it, where a
   sample's colour usually differs. Lab makes that distance roughly perceptual. A variance
   floor (``noise_floor``) keeps a perfectly flat synthetic table from giving zero spread.
4. **Flood fill**: background candidates are the valid pixels within Mahalanobis distance
   ``tolerance`` of the model; the background is the candidates 4-connected to an inlier border
   pixel. This is exactly ``cv2.floodFill`` with ``FLOODFILL_FIXED_RANGE`` on the distance map,
   seeded at every inlier, done in one pass with ``cv2.connectedComponents``.
5. **Shading**: a table is rarely lit evenly (light fall-off, vignetting), so its centre, next to
   the sample, can be brighter than anything on the border. The fill is repeated
   (``refine_passes``) against a *local* background colour: the Gaussian-weighted mean
   (``shading_sigma``) of the background found so far, excluding everything else (normalised
   convolution), with the covariance of the residuals. It follows slow shading, keeps the
   grain's spread, and is never pulled towards the sample.
6. **Clean-up**: foreground = valid and not background; a morphological opening (``open_radius``)
   cuts thin spurs and speckle, a closing (``close_radius``) fills notches where sample pixels
   resemble the table at its edge; the largest 8-connected component is the sample; enclosed
   holes (not connected to the image edge or a seed) are filled.
   Optionally (``sample_tolerance``, :func:`drop_foreign`), parts unlike the sample's own
   colour model are cut off first: marks printed on a base plate that touch a plain sample.
7. **Edges** (``edge_refine``): a threshold near the background colour makes every partly
   covered edge pixel sample, so the mask would be ~0.5 px too large all round; each boundary
   pixel is re-decided by whether it is at least half sample (:func:`refine_edges`).

Pixels with ``valid`` False (no frame covered them) are *unknown*: never border samples, never
background (the fill does not pass through them) and never part of the mask. With the usual
compositors the reference covers every pixel, so this only matters for partial composites.
Where the sample crosses the image border its border pixels are outliers, so they seed nothing
and the mask reaches the edge.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from difftex import run_warnings
from difftex.artifacts import Image, Mask
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param, StageConfig
from difftex.stage import Stage, StageContext

from .background import (
    SegmentationError,
    _components_touching,
    _disk,
    border_pixels,
    denoise,
    drop_foreign,
    fit_background,
    local_background,
    mahalanobis,
    masked_mean_cov,
    refine_edges,
)

#: largest opening/closing radius, px: a disk's morphology costs about its diameter per pixel
#: (an opening of radius 64 of a 1600-px image takes about a second, 5000 hung)
MAX_RADIUS = 64
#: a mask under this share of the frame is warned about (run_warnings.MASK_TINY)
MASK_TINY_FRACTION = 0.02
#: "the sample fills the frame" (:func:`check_segmentation`): more than this share of the mask's
#: outline on the image border, or a mask under FILL_TINY_AREA of the image cut out of a
#: border whose lightness spread (Lab L sd) exceeds FILL_TEXTURED_L_SD (plain tables: 0.5-2;
#: the Oxford wall's brick: 11-22, where the fill leaves blobs of 0.03-1 %)
FILL_OUTLINE_SHARE = 0.5
FILL_TINY_AREA = 0.05
FILL_TEXTURED_L_SD = 4.0
FILL_ADVICE = (
    "the sample seems to fill the frame: use pipelines/wall.yaml (segmenter.full_frame) "
    "or give --corners"
)


@dataclass
class Segmentation:
    """Result of :func:`segment_floodfill`: the mask (True = sample), the per-pixel Mahalanobis
    distance to the background model, and a JSON-able record of what was decided."""

    mask: np.ndarray
    distance: np.ndarray
    record: dict


def segment_floodfill(
    image: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    border_width: float = 0.03,
    outlier_sigma: float = 3.0,
    tolerance: float = 4.0,
    noise_floor: float = 0.5,
    median_ksize: int = 3,
    shading_sigma: float = 0.05,
    refine_passes: int = 4,
    open_radius: int = 2,
    close_radius: int = 4,
    edge_refine: bool = True,
    sample_tolerance: float = 0.0,
) -> Segmentation:
    """The sample mask of a highlight-free BGR float image (``valid``: pixels holding data).

    See the module docstring for the method. Raises :class:`SegmentationError` when no
    background model can be built or nothing is left for the sample.
    """
    h, w = image.shape[:2]
    valid = np.ones((h, w), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    clean = denoise(image, median_ksize)
    lab = cv2.cvtColor(clean, cv2.COLOR_BGR2Lab)
    band, band_px = border_pixels((h, w), border_width)
    border = band & valid
    if border.sum() < 4:
        raise SegmentationError("no valid pixels near the image border", fix="raise border_width")
    samples = lab[border]
    mean, cov, inliers = fit_background(samples, outlier_sigma, noise_floor)
    distance = mahalanobis(lab, mean, cov)
    candidate = valid & (distance <= tolerance)
    border_seeds = np.zeros((h, w), dtype=bool)
    border_seeds[border] = inliers
    seeds = border_seeds & candidate
    background = _components_touching(candidate, seeds, connectivity=4)
    if not background.any():
        raise SegmentationError(
            "no border pixel is within tolerance of the background model", fix="raise tolerance"
        )
    global_fraction = float(background.mean())

    sigma_px = shading_sigma * min(h, w) if shading_sigma < 1 else shading_sigma
    passes = 0
    residual_cov = cov
    while passes < refine_passes and background.sum() >= 4 and sigma_px > 0:
        residual = local_background(lab, background, sigma_px, mean)
        np.subtract(lab, residual, out=residual)  # lab - local, in the local model's memory
        residual_cov = masked_mean_cov(residual, background)[1] + np.eye(3) * noise_floor**2
        distance = mahalanobis(residual, np.zeros(3), residual_cov)
        candidate = valid & (distance <= tolerance)
        seeds = border_seeds & candidate
        refined = _components_touching(candidate, seeds, connectivity=4)
        passes += 1
        if np.array_equal(refined, background):
            break
        background = refined

    fg = (valid & ~background).astype(np.uint8)
    if open_radius > 0:
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, _disk(open_radius))
    if close_radius > 0:
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, _disk(close_radius))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n < 2:
        raise SegmentationError(
            "everything matched the background colour: no sample found",
            fix=f"lower tolerance; or, {FILL_ADVICE}",
        )
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = 1 + int(np.argmax(areas))
    mask = labels == largest
    foreign_px = 0
    if sample_tolerance > 0:
        mask, foreign_px = drop_foreign(lab, mask, sample_tolerance, noise_floor, open_radius)
    edge = np.zeros((h, w), dtype=bool)
    edge[0] = edge[-1] = edge[:, 0] = edge[:, -1] = True
    outside = _components_touching(~mask, edge | seeds, connectivity=4)
    holes = ~mask & ~outside
    mask |= holes
    mask &= valid
    edge_changed = 0
    if edge_refine:
        refined_mask = refine_edges(clean, mask, valid)
        edge_changed = int((refined_mask != mask).sum())
        mask = refined_mask
    if not mask.any():
        raise SegmentationError("no sample left after clean-up", fix="lower open_radius")

    ys, xs = np.nonzero(mask)
    outline_border = outline_border_share(mask)
    touches = [
        side
        for side, hit in (
            ("top", ys.min() == 0),
            ("bottom", ys.max() == h - 1),
            ("left", xs.min() == 0),
            ("right", xs.max() == w - 1),
        )
        if hit
    ]
    record = {
        "border_width_px": band_px,
        "border_samples": int(border.sum()),
        "border_inliers": int(inliers.sum()),
        "border_inlier_fraction": float(inliers.mean()),
        "background_lab_mean": [round(float(v), 3) for v in mean],
        "background_lab_sd": [round(float(v), 3) for v in np.sqrt(np.diag(cov))],
        "tolerance": float(tolerance),
        "background_fraction_global_model": global_fraction,
        "shading_sigma_px": float(sigma_px),
        "refine_passes": passes,
        "background_residual_sd": [round(float(v), 3) for v in np.sqrt(np.diag(residual_cov))],
        "background_fraction": float(background.mean()),
        "area_fraction": float(mask.mean()),
        "bbox_xywh": [
            int(xs.min()),
            int(ys.min()),
            int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1),
        ],
        "touches_border": touches,
        "outline_border_fraction": round(outline_border, 4),
        "components_dropped": int(n - 2),
        "area_dropped_px": int(areas.sum() - areas.max()),
        "holes_filled_px": int(holes.sum()),
        "foreign_px_dropped": foreign_px,
        "edge_pixels_changed": edge_changed,
        "unknown_px": int((~valid).sum()),
    }
    return Segmentation(mask, distance, record)


def outline_border_share(mask: np.ndarray) -> float:
    """The share of the mask's outline pixels (mask pixels with a 4-neighbour outside the mask
    or the image) that lie on the image border: 0 for a sample inside the view, 1 for a mask
    that is the whole image."""
    m8 = np.ascontiguousarray(mask, dtype=np.uint8)
    inner = cv2.erode(
        m8,
        cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    outline = mask & ~inner.astype(bool)
    total = int(outline.sum())
    if total == 0:
        return 0.0
    on_edge = (
        int(outline[0].sum())
        + int(outline[-1].sum())
        + int(outline[1:-1, 0].sum())
        + int(outline[1:-1, -1].sum())
    )
    return on_edge / total


def mask_overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Debug picture: the image, the sample tinted green, its outline in red (uint8 BGR)."""
    base = np.clip(np.rint(np.asarray(image, dtype=np.float32) * 255), 0, 255).astype(np.uint8)
    tint = base.copy()
    tint[mask] = (0.6 * tint[mask] + 0.4 * np.array([0, 255, 0])).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tint, contours, -1, (0, 0, 255), 1)
    return tint


@dataclass(frozen=True)
class SegmenterConfig(StageConfig):
    """``segmenter.floodfill``'s parameters, typed (see :attr:`FloodfillSegmenter.params`)."""

    border_width: float
    outlier_sigma: float
    tolerance: float
    noise_floor: float
    median_ksize: int
    shading_sigma: float
    refine_passes: int
    edge_refine: bool
    open_radius: int
    close_radius: int
    sample_tolerance: float
    min_area_fraction: float
    working_size: int | None
    fill_check: bool

    def segment_options(self) -> dict:
        """The keyword arguments of :func:`segment_floodfill`."""
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name not in ("min_area_fraction", "working_size", "fill_check")
        }


def working_copy(pixels: np.ndarray, valid: np.ndarray | None, working_size: int | None):
    """(pixels, valid, scale): the image reduced (INTER_AREA) to a long side of at most
    ``working_size``; a reduced pixel is valid where all it covers is."""
    h, w = pixels.shape[:2]
    if not working_size or max(h, w) <= working_size:
        return pixels, valid, 1.0
    scale = working_size / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    pixels = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
    if valid is not None:
        valid = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.999
    return pixels, valid, scale


def full_size_mask(mask: np.ndarray, shape, valid: np.ndarray | None) -> np.ndarray:
    """A working-size mask scaled back to ``shape`` (bilinear, >= 0.5), within ``valid``."""
    h, w = shape[:2]
    mask = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) >= 0.5
    if valid is not None:
        mask &= valid
    return mask


def check_segmentation(
    ctx: StageContext, capture: Capture, record: dict, config: SegmenterConfig
) -> None:
    """Refuse a mask that looks cut out of a surface filling the frame (``fill_check``: most
    of its outline on the image border, or a tiny mask inside a textured border), then a
    sample below ``min_area_fraction`` (StageError); warn when the border or the mask suggests
    the sample fills the frame."""
    if config.fill_check:
        share, area = record["outline_border_fraction"], record["area_fraction"]
        textured = record["background_lab_sd"][0]
        if share > FILL_OUTLINE_SHARE:
            raise StageError(
                f"{share:.0%} of the sample mask's outline lies on the image border "
                f"(the mask covers {area:.1%} of the image)",
                path=capture.yaml_path,
                fix=f"{FILL_ADVICE} (or set fill_check: false)",
            )
        if area < FILL_TINY_AREA and textured > FILL_TEXTURED_L_SD:
            raise StageError(
                f"the sample found covers only {area:.2%} of the image and the "
                f"border is textured (lightness sd {textured:.1f}, a plain table "
                f"under {FILL_TEXTURED_L_SD:g})",
                path=capture.yaml_path,
                fix=f"{FILL_ADVICE} (or set fill_check: false)",
            )
    if record["area_fraction"] < config.min_area_fraction:
        raise StageError(
            f"the sample found covers only {record['area_fraction']:.2%} of the image",
            path=capture.yaml_path,
            fix="lower tolerance or min_area_fraction",
        )
    if record["border_inlier_fraction"] < 0.5:
        ctx.warn(
            f"only {record['border_inlier_fraction']:.0%} of the border looks like "
            f"background: the sample may fill the frame (raise border_width?)"
        )
    if record["area_fraction"] > 0.95:
        ctx.warn("the mask covers almost the whole image: little background was found")
    if record["area_fraction"] < MASK_TINY_FRACTION:  # a sliver, though above the minimum
        ctx.warn(
            f"the sample mask covers only {record['area_fraction']:.1%} of the frame "
            f"(under {MASK_TINY_FRACTION:.0%}): the texture will be small and may be the "
            f"wrong region (see debug/{ctx.stage_id}-mask.png)",
            code=run_warnings.MASK_TINY,
        )
    if record["touches_border"]:
        ctx.warn(
            f"the sample mask touches the {', '.join(record['touches_border'])} edge of "
            f"the frame: the sample may be cut off (see debug/{ctx.stage_id}-mask.png)",
            code=run_warnings.MASK_BORDER,
        )


class FloodfillSegmenter(Stage):
    name = "segmenter.floodfill"
    summary = "sample mask by flood-filling the background from robust border colour samples"
    inputs = {"capture": Capture, "diffuse": Image}
    outputs = {"mask": Mask}
    params = (
        Param(
            "border_width",
            "float",
            0.03,
            "band along the image edge sampled as background: "
            "a fraction of the shorter side if < 1, else pixels",
            minimum=0.0,
            maximum=4096.0,
        ),
        Param(
            "outlier_sigma",
            "float",
            3.0,
            "border samples farther than this many robust "
            "deviations (MAD) from the median background colour are ignored",
            minimum=0.5,
            maximum=100.0,
        ),
        Param(
            "tolerance",
            "float",
            4.0,
            "Mahalanobis distance (Lab) to the background model "
            "under which a connected pixel is background",
            minimum=0.1,
            maximum=1000.0,
        ),
        Param(
            "noise_floor",
            "float",
            0.5,
            "smallest background spread per Lab channel (Lab channels span about 100 to 255)",
            minimum=0.01,
            maximum=100.0,
        ),
        Param(
            "median_ksize",
            "int",
            3,
            "median filter before segmenting (1 = none)",
            choices=(1, 3, 5),
        ),
        Param(
            "shading_sigma",
            "float",
            0.05,
            "scale of the local background colour that follows "
            "slow shading of the table: a fraction of the shorter side if < 1, else pixels; "
            "0 = one global colour model",
            minimum=0.0,
            maximum=4096.0,
        ),
        Param(
            "refine_passes",
            "int",
            4,
            "at most this many flood fills repeated with the local "
            "background model, each reaching further into shading (0 = global model only)",
            minimum=0,
            maximum=100,
        ),
        Param(
            "edge_refine",
            "bool",
            True,
            "move edge pixels to the side they are mostly on "
            "(removes the half-pixel growth of a threshold near the background colour)",
        ),
        Param(
            "open_radius",
            "int",
            2,
            "opening radius in px (removes spurs and speckle)",
            minimum=0,
            maximum=MAX_RADIUS,
        ),
        Param(
            "close_radius",
            "int",
            4,
            "closing radius in px (fills notches at the edge)",
            minimum=0,
            maximum=MAX_RADIUS,
        ),
        Param(
            "sample_tolerance",
            "float",
            0.0,
            "if > 0, cut off parts of the mask farther than "
            "this Mahalanobis distance from the sample's own (single) colour model, e.g. dark "
            "marks of a printed base plate touching a plain sample; off by default: it cuts "
            "into multi-coloured samples (tiles, grout)",
            minimum=0.0,
            maximum=1000.0,
        ),
        Param(
            "min_area_fraction",
            "float",
            0.01,
            "smallest acceptable sample area as a fraction of the image",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "working_size",
            "int",
            1600,
            "segment at most this long side (px) and scale the mask back up (null: full "
            "size); the fitter refines the edges against the full-size image anyway",
            minimum=64,
            maximum=65536,
            nullable=True,
        ),
        Param(
            "fill_check",
            "bool",
            True,
            "refuse a mask that looks cut out of a surface "
            "filling the frame (most of its outline on the image border, or a tiny mask in "
            "a textured border) with advice: pipelines/wall.yaml or --corners",
        ),
    )
    version = "1"

    def run(self, ctx: StageContext, capture: Capture, diffuse: Image):
        config = SegmenterConfig.from_params(ctx.params)
        pixels, valid, scale = working_copy(diffuse.pixels, diffuse.valid, config.working_size)
        try:
            seg = segment_floodfill(pixels, valid, **config.segment_options())
        except SegmentationError as exc:
            raise StageError(
                f"segmentation failed: {exc}", path=capture.yaml_path, fix=exc.fix
            ) from None
        mask, record = seg.mask, seg.record
        if scale != 1.0:
            mask = full_size_mask(mask, diffuse.pixels.shape, diffuse.valid)
            record["working_size"] = [int(pixels.shape[1]), int(pixels.shape[0])]
        ctx.record.update(record)
        check_segmentation(ctx, capture, record, config)
        if ctx.debug_enabled:
            ctx.debug("mask", mask_overlay(diffuse.pixels, mask))
            ctx.debug(
                "distance",
                np.clip(seg.distance / (2 * config.tolerance), 0, 1)
                .astype(np.float32)[..., None]
                .repeat(3, axis=2),
            )
        return {
            "mask": Mask(
                mask=mask,
                info={
                    "area_fraction": record["area_fraction"],
                    "touches_border": record["touches_border"],
                },
            )
        }
