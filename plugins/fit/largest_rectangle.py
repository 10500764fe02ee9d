"""The ``fitter.largest_rectangle`` stage: the largest axis-aligned rectangle of the reference
image inside the mask, for a surface larger than the view (a wall, a floor: ``segmenter.full_frame``
gives the mask, ``pipelines/wall.yaml`` the pipeline).

Why axis-aligned: when the surface fills the frame there is no outline to fit; the texture is
the part of the reference view that the frames cover, rectified as it is seen. The reference
view is taken as square-on (the photographer faces the wall), so the texture's rectangle is a
rectangle of the image itself, and the largest one inside the mask keeps the most of it. With
the whole frame covered it is the whole image, corners (-0.5, -0.5) ... (W - 0.5, H - 0.5) (the
outer edges of the corner pixels, the project's corner convention: plugins/reproject/warp.py),
so the texture is the diffuse image pixel for pixel.

The search (:func:`largest_rectangle`) is the maximal-rectangle dynamic programme over rows: for
each row, every column's run of mask pixels upwards (``height``) and the widest span
``[left, right)`` that run can keep (the tightest bounds of the rows it spans), each row done in
a few numpy passes (running maximum / minimum accumulations for the nearest gaps). Exact, and
O(W x H) work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from difftex.artifacts import Image, Mask, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import plane_homography
from difftex.params import Param, StageConfig
from difftex.stage import Stage

from .annealing import plane_aspect
from .stage import capture_geometry, quad_picture


def largest_rectangle(mask) -> tuple[int, int, int, int] | None:
    """The largest axis-aligned rectangle of True pixels in a bool H x W ``mask``.

    Returns ``(x0, y0, x1, y1)`` with exclusive ends (pixels ``x0 <= x < x1``, ``y0 <= y < y1``),
    or None when the mask is empty. Among rectangles of equal area the one whose bottom row comes
    first wins, then the leftmost (deterministic).
    """
    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    if m.all():  # the common full-frame case, without the row passes
        return (0, 0, w, h)
    idx = np.arange(w)
    height = np.zeros(w, dtype=np.int64)
    left = np.zeros(w, dtype=np.int64)
    right = np.full(w, w, dtype=np.int64)
    best, best_area = None, 0
    for y in range(h):
        row = m[y]
        height = np.where(row, height + 1, 0)
        # first column after the nearest gap to the left, first gap at or right of each column
        gap_left = np.maximum.accumulate(np.where(row, 0, idx + 1))
        gap_right = np.minimum.accumulate(np.where(row, w, idx)[::-1])[::-1]
        left = np.where(row, np.maximum(left, gap_left), 0)
        right = np.where(row, np.minimum(right, gap_right), w)
        area = (right - left) * height
        x = int(np.argmax(area))
        if area[x] > best_area:
            best_area = int(area[x])
            best = (int(left[x]), y - int(height[x]) + 1, int(right[x]), y + 1)
    return best


def rectangle_corners(rect) -> np.ndarray:
    """(4, 2) corners, texture order TL, TR, BR, BL, of the pixels ``(x0, y0, x1, y1)`` (ends
    exclusive): their outer edges, half a pixel beyond the outermost pixel centres."""
    x0, y0, x1, y1 = rect
    return np.array(
        [[x0 - 0.5, y0 - 0.5], [x1 - 0.5, y0 - 0.5], [x1 - 0.5, y1 - 0.5], [x0 - 0.5, y1 - 0.5]],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class LargestRectangleConfig(StageConfig):
    """``fitter.largest_rectangle``'s parameters, typed."""

    min_area_fraction: float
    use_orientation: bool


class LargestRectangleFitter(Stage):
    """``fitter.largest_rectangle``: see the module doc (numpy; the reference is the code)."""

    name = "fitter.largest_rectangle"
    summary = "largest axis-aligned rectangle of the reference image inside the mask (walls)"
    inputs = {"capture": Capture, "diffuse": Image, "mask": Mask}
    outputs = {"quad": Quad}
    products = {"quad": "corners"}
    params = (
        Param(
            "min_area_fraction",
            "float",
            0.05,
            "refuse a rectangle smaller than this fraction of the image",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "use_orientation",
            "bool",
            False,
            "compute the aspect through the reference "
            "frame's IMU orientation (a floor); false: the view is square-on (a wall)",
        ),
    )
    version = "1"

    def run(self, ctx, capture, diffuse, mask):
        config = LargestRectangleConfig.from_params(ctx.params)
        m = np.asarray(mask.mask, dtype=bool)
        if diffuse.pixels.shape[:2] != m.shape:
            raise StageError(
                f"{ctx.stage_id}: the mask is {m.shape[1]}x{m.shape[0]} but the "
                f"diffuse image is {diffuse.pixels.shape[1]}x"
                f"{diffuse.pixels.shape[0]}",
                capture.yaml_path,
                fix="give the fitter the segmenter's mask of this diffuse image",
            )
        rect = largest_rectangle(m)
        area = 0 if rect is None else (rect[2] - rect[0]) * (rect[3] - rect[1])
        fraction = area / m.size
        if rect is None or fraction < config.min_area_fraction:
            ctx.debug("quad", quad_picture(m, None))
            raise StageError(
                f"{ctx.stage_id}: the largest rectangle inside the mask covers "
                f"{fraction:.2%} of the image (the mask {m.mean():.1%})",
                capture.yaml_path,
                fix="check the segmenter's mask (debug picture) or lower min_area_fraction",
            )
        corners = rectangle_corners(rect)
        K, R, source = capture_geometry(ctx, capture, m.shape)
        with np.errstate(all="ignore"):
            H_inv = np.linalg.inv(plane_homography(K, R))
        aspect = plane_aspect(corners, H_inv)
        if not np.isfinite(aspect) or aspect <= 0:
            raise StageError(
                f"{ctx.stage_id}: the camera gives the rectangle an aspect of {aspect}",
                capture.yaml_path,
                fix="check camera fx, fy, cx and cy in capture.yaml, or set use_orientation: false",
            )
        ctx.record.update(
            jsonable(
                {
                    "rect_xywh": [rect[0], rect[1], rect[2] - rect[0], rect[3] - rect[1]],
                    "area_fraction": round(fraction, 6),
                    "full_frame": area == m.size,
                    "projection": source,
                    "corners": corners,
                    "aspect": aspect,
                }
            )
        )
        if ctx.debug_enabled:
            ctx.debug("quad", quad_picture(m, corners))
        return {
            "quad": Quad(
                corners=corners,
                aspect=aspect,
                info=jsonable({"area_px": area, "projection": source, "refined": False}),
            )
        }
