"""The ``segmenter.full_frame`` stage: the sample is the whole frame, where the composite has data.

For a surface larger than the view (a wall, a floor, any sample that fills every photo) there is
no background to flood from the border: :mod:`.floodfill` would cut a blob of unusual colour out
of the surface. Here the mask is the diffuse image's coverage (``Image.valid``: the pixels at
least one kept frame contributed to; all of them when the compositor includes the reference,
as the usual ones do), optionally shrunk by ``margin`` pixels, from the frame's edges too (lens
vignetting and distortion are worst there). ``fitter.largest_rectangle`` then puts the quad on
the largest axis-aligned rectangle inside it; ``pipelines/wall.yaml`` wires the two.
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

#: largest margin, px: a square erosion costs a few passes whatever its size, but a larger
#: margin leaves nothing of any phone photo
MAX_MARGIN = 1024


def full_frame_mask(valid: np.ndarray | None, shape, margin: int = 0) -> np.ndarray:
    """The covered pixels (``valid``; None: all of ``shape``), eroded by a ``margin`` px square
    with the outside of the image counted as uncovered, so the frame's edges shrink too."""
    h, w = shape[:2]
    mask = np.ones((h, w), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if margin <= 0:
        return mask.copy()
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    eroded = cv2.erode(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return eroded.astype(bool)


def touching_sides(mask: np.ndarray) -> list[str]:
    """The image sides the mask reaches (as ``segmenter.floodfill`` records them)."""
    return [
        side
        for side, line in (
            ("top", mask[0]),
            ("bottom", mask[-1]),
            ("left", mask[:, 0]),
            ("right", mask[:, -1]),
        )
        if line.any()
    ]


class FullFrameSegmenter(Stage):
    """``segmenter.full_frame``: see the module doc (numpy/OpenCV; the reference is the code)."""

    name = "segmenter.full_frame"
    summary = "the whole frame where the composite has data (walls, floors: larger than the view)"
    inputs = {"capture": Capture, "diffuse": Image}
    outputs = {"mask": Mask}
    params = (
        Param(
            "margin",
            "int",
            0,
            "shrink the covered area by this many pixels, from the image's edges too",
            minimum=0,
            maximum=MAX_MARGIN,
        ),
    )
    version = "1"

    def run(self, ctx, capture, diffuse):
        margin = int(ctx.params["margin"])
        mask = full_frame_mask(diffuse.valid, diffuse.pixels.shape, margin)
        covered = 1.0 if diffuse.valid is None else float(np.mean(diffuse.valid))
        if not mask.any():
            raise StageError(
                f"{ctx.stage_id}: nothing is left of the frame ({covered:.1%} "
                f"covered) after a margin of {margin} px",
                capture.yaml_path,
                fix="lower margin",
            )
        sides = touching_sides(mask)
        ctx.record.update(
            {
                "coverage_fraction": round(covered, 6),
                "margin_px": margin,
                "area_fraction": round(float(mask.mean()), 6),
                "touches_border": sides,
            }
        )
        if ctx.debug_enabled:
            ctx.debug("mask", mask_overlay(diffuse.pixels, mask))
        return {
            "mask": Mask(
                mask=mask, info={"area_fraction": float(mask.mean()), "touches_border": sides}
            )
        }
