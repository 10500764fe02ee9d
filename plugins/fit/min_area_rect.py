"""The ``fitter.min_area_rect`` stage: the sample's quad as the naive OpenCV script finds it.

``cv2.minAreaRect`` of the mask's largest outer contour: the smallest rotated rectangle around
the sample as the reference image shows it. Its four corners, put in the texture's order
(clockwise on screen, corner 0 the one that makes texture "up" point up:
:func:`.annealing.order_corners`), are the quad. The contour runs through the centres of the
sample's outermost pixels while a quad's corners are the material's edges (DESIGN.md), so the
rectangle is grown by ``edge_offset_px`` on every side (half a pixel: from the outer pixels'
centres to their outer edges).

Why it exists: it is the reference row "what a user would write" (``pipelines/naive.yaml``).
It is an image-space rectangle, not a projected one: under perspective the sample's outline is
a general quadrilateral and the rectangle around it keeps background in two corners; it also
grows around any spur the segmentation leaves. ``fitter.annealing`` is the one to use.
"""

from __future__ import annotations

import cv2
import numpy as np

from difftex.artifacts import Image, Mask, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import plane_homography
from difftex.params import Param
from difftex.stage import Stage

from .annealing import order_corners, plane_aspect
from .stage import capture_geometry, quad_picture


def largest_contour(mask: np.ndarray) -> np.ndarray | None:
    """The outer contour (N x 2 points, pixel centres) of the mask's largest region."""
    contours, _ = cv2.findContours(
        np.asarray(mask, dtype=np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    if not contours:
        return None
    best = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    return best.reshape(-1, 2)


def min_area_rect_corners(mask: np.ndarray, edge_offset_px: float = 0.5) -> np.ndarray | None:
    """(4, 2) corners of the minimum-area rectangle around the largest region, grown by
    ``edge_offset_px`` on every side, in cv2.boxPoints order (not yet the texture order)."""
    contour = largest_contour(mask)
    if contour is None:
        return None
    (cx, cy), (w, h), angle = cv2.minAreaRect(contour.astype(np.float32))
    grown = ((cx, cy), (w + 2.0 * edge_offset_px, h + 2.0 * edge_offset_px), angle)
    return cv2.boxPoints(grown).astype(np.float64)


class MinAreaRectFitter(Stage):
    """``fitter.min_area_rect``: see the module doc (OpenCV; the reference is the code)."""

    name = "fitter.min_area_rect"
    summary = "cv2.minAreaRect of the mask's largest contour (the naive script's quad)"
    inputs = {"capture": Capture, "diffuse": Image, "mask": Mask}
    outputs = {"quad": Quad}
    products = {"quad": "corners"}
    params = (
        Param(
            "edge_offset_px",
            "float",
            0.5,
            "grow the rectangle by this many pixels on every side (the contour runs through "
            "the outer pixels' centres; the material's edge lies half a pixel beyond)",
            minimum=0.0,
            maximum=16.0,
        ),
        Param(
            "use_orientation",
            "bool",
            True,
            "compute the texture's aspect through the reference frame's IMU orientation; "
            "false: as seen (square-on)",
        ),
    )
    version = "1"

    def run(self, ctx, capture, diffuse, mask):
        m = np.asarray(mask.mask, dtype=bool)
        if diffuse.pixels.shape[:2] != m.shape:
            raise StageError(
                f"{ctx.stage_id}: the mask is {m.shape[1]}x{m.shape[0]} but the diffuse "
                f"image is {diffuse.pixels.shape[1]}x{diffuse.pixels.shape[0]}",
                capture.yaml_path,
                fix="give the fitter the segmenter's mask of this diffuse image",
            )
        box = min_area_rect_corners(m, float(ctx.params["edge_offset_px"]))
        if box is None:
            raise StageError(
                f"{ctx.stage_id}: the mask is empty",
                capture.yaml_path,
                fix="check the segmenter's mask (debug picture)",
            )
        K, R, source = capture_geometry(ctx, capture, m.shape)
        with np.errstate(all="ignore"):
            H_inv = np.linalg.inv(plane_homography(K, R))
        corners, aspect = order_corners(box, H_inv)
        if not np.isfinite(aspect) or aspect <= 0:
            aspect = plane_aspect(corners, np.linalg.inv(plane_homography(K, None)))
            ctx.warn(f"the camera gives the rectangle no aspect; using the image's ({aspect:.3f})")
        ctx.record.update(
            jsonable(
                {
                    "corners": corners,
                    "aspect": aspect,
                    "geometry": source,
                    "area_px": float(abs(cv2.contourArea(box.astype(np.float32)))),
                }
            )
        )
        if ctx.debug_enabled:
            ctx.debug("quad", quad_picture(m, corners))
        return {"quad": Quad(corners=corners, aspect=aspect, info={"geometry": source})}
