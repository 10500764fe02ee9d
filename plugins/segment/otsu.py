"""The ``segmenter.otsu`` stage: the sample as the naive OpenCV script finds it.

Otsu's threshold on the grey diffuse image splits it into bright and dark; the sample is the
largest 8-connected component of one side. Which side: the photographer frames the sample with
table around it, so the sample's component is the one that touches the image border least (the
background's component runs along the border). Enclosed holes are filled.

Why it exists: it is the reference row "what a user would write" (``pipelines/naive.yaml``), the
floor a real method must beat, not a method itself; ``segmenter.floodfill`` is the one to use.
It fails where Otsu does: a sample whose grey level overlaps the table's, glare left in the
diffuse image, shading across a plain table.
"""

from __future__ import annotations

import cv2
import numpy as np

from difftex.artifacts import Image, Mask
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param
from difftex.stage import Stage

from .floodfill import mask_overlay
from .full_frame import touching_sides


def grey_levels(pixels: np.ndarray) -> np.ndarray:
    """The diffuse image (BGR float in [0, 1]) as 8-bit grey, as cv2.imread + cvtColor would
    give it."""
    u8 = np.clip(np.rint(np.asarray(pixels, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_BGR2GRAY) if u8.ndim == 3 else u8


def otsu_threshold(grey: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Otsu's threshold of the 8-bit ``grey`` over the ``valid`` pixels (all when None)."""
    values = grey if valid is None else grey[np.asarray(valid, dtype=bool)]
    values = np.ascontiguousarray(values.reshape(-1, 1))
    t, _ = cv2.threshold(values, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(t)


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a bool mask (empty when the mask is)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def border_count(mask: np.ndarray) -> int:
    """Pixels of ``mask`` on the image's outermost rows and columns."""
    edge = np.zeros_like(mask, dtype=bool)
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
    return int(np.count_nonzero(mask & edge))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every region of False not connected to the image border set True."""
    inverse = (~mask).astype(np.uint8)
    n, labels = cv2.connectedComponents(inverse, connectivity=4)
    outside = np.unique(np.concatenate([labels[0, :], labels[-1, :], labels[:, 0], labels[:, -1]]))
    holes = (labels > 0) & ~np.isin(labels, outside)
    return mask | holes


def segment_otsu(
    pixels: np.ndarray, valid: np.ndarray | None = None, holes: bool = True
) -> tuple[np.ndarray, dict]:
    """``(mask, info)``: the sample by Otsu's threshold (see the module doc)."""
    grey = grey_levels(pixels)
    ok = np.ones(grey.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    t = otsu_threshold(grey, valid)
    sides = {"bright": (grey > t) & ok, "dark": (grey <= t) & ok}
    candidates = {}
    for name, side in sides.items():
        component = largest_component(side)
        candidates[name] = (border_count(component), -int(component.sum()), component)
    # the side whose largest component touches the border least; a tie: the larger one
    polarity = min(candidates, key=lambda k: candidates[k][:2])
    mask = candidates[polarity][2]
    if holes and mask.any():
        mask = fill_holes(mask) & ok
    info = {
        "threshold": t,
        "polarity": polarity,
        "border_pixels": {k: v[0] for k, v in candidates.items()},
        "area_fraction": float(mask.mean()),
        "touches_border": touching_sides(mask),
    }
    return mask, info


class OtsuSegmenter(Stage):
    """``segmenter.otsu``: see the module doc (OpenCV; the reference is the code)."""

    name = "segmenter.otsu"
    summary = "Otsu threshold of the grey diffuse image, largest component (the naive script's)"
    inputs = {"capture": Capture, "diffuse": Image}
    outputs = {"mask": Mask}
    params = (Param("fill_holes", "bool", True, "fill holes enclosed by the sample's component"),)
    version = "1"

    def run(self, ctx, capture, diffuse):
        mask, info = segment_otsu(diffuse.pixels, diffuse.valid, ctx.params["fill_holes"])
        if not mask.any():
            raise StageError(
                f"{ctx.stage_id}: Otsu's threshold ({info['threshold']:g}) leaves no sample",
                capture.yaml_path,
                fix="the diffuse image is flat; use segmenter.floodfill",
            )
        ctx.record.update(
            {
                "threshold": info["threshold"],
                "polarity": info["polarity"],
                "border_pixels": info["border_pixels"],
                "area_fraction": round(info["area_fraction"], 6),
                "touches_border": info["touches_border"],
            }
        )
        if ctx.debug_enabled:
            ctx.debug("mask", mask_overlay(diffuse.pixels, mask))
        return {
            "mask": Mask(
                mask=mask,
                info={
                    "area_fraction": info["area_fraction"],
                    "touches_border": info["touches_border"],
                },
            )
        }
