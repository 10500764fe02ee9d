"""The ``fitter.manual`` stage: the quad as the user gives it (``difftex run ... --corners``).

When the segmenter cannot find the sample (it fills the frame, or its table looks like it), the
user reads the four corners off the reference image and the pipeline's segment and fit stages
are replaced by this one (:func:`difftex.pipeline.use_corners`). ``corners`` is
``[x1, y1, x2, y2, x3, y3, x4, y4]``: reference-image pixels (OpenCV: the centre of the top-left
pixel is (0, 0)) of the texture's corners (0, 0), (W, 0), (W, H), (0, H), i.e. the material's
outer edges, clockwise on screen: top-left, top-right, bottom-right, bottom-left of the texture
(the project's corner convention, plugins/reproject/warp.py and docs/DESIGN.md). They are used
as given, not reordered, so corner 1 is where the texture's top-left will be.

Checked when the pipeline loads (:func:`check_corners`): eight finite numbers, a convex quad
that is clockwise on screen (counter-clockwise would mirror the texture) and not degenerate
(each corner turns by more than :data:`MIN_TURN_SINE`, area at least one pixel); when the stage
runs, within :data:`IMAGE_SIZES` image sizes of the reference image. The aspect (metric width /
height) is ``aspect`` if given, else the quad's on the plane seen through the reference frame's
IMU orientation, as ``fitter.annealing`` computes it, so the same corners give the same texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from difftex.artifacts import Image, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param, ParamConflict, StageConfig
from difftex.stage import Stage

from .annealing import plane_aspect
from .rectangle import signed_area
from .stage import capture_geometry, quad_picture, rectangle_problem

#: least sine of each corner's turn: a corner of under 0.06 degrees is a degenerate quad
MIN_TURN_SINE = 1e-3
#: corners may lie this many image sizes beyond the reference image (a sample cut by the
#: border has corners outside it), no further
IMAGE_SIZES = 2.0
#: largest coordinate accepted at load time, before the image size is known (px)
MAX_COORDINATE = 1e6

FIX = (
    "give 8 numbers x1,y1,...,x4,y4: the texture's top-left, top-right, bottom-right and "
    "bottom-left corners in reference-image pixels, clockwise on screen"
)


def check_corners(corners) -> np.ndarray:
    """The (4, 2) quad of a list of 8 numbers; :class:`ParamConflict` naming what is wrong."""
    values = [] if corners is None else list(corners)
    if len(values) != 8:
        raise ParamConflict(f"corners must be 8 numbers (4 x, y pairs), not {len(values)}", FIX)
    quad = np.asarray(values, dtype=np.float64).reshape(4, 2)
    if not np.all(np.isfinite(quad)) or np.abs(quad).max() > MAX_COORDINATE:
        raise ParamConflict(
            f"corners must be finite pixel coordinates of at most "
            f"{MAX_COORDINATE:g}, not {quad.tolist()}",
            FIX,
        )
    edges = np.roll(quad, -1, axis=0) - quad
    lengths = np.linalg.norm(edges, axis=1)
    if lengths.min() < 1.0:
        raise ParamConflict(
            f"corners {quad.tolist()} are a degenerate quad (an edge under one pixel)", FIX
        )
    prev = np.roll(edges, 1, axis=0)
    turns = (prev[:, 0] * edges[:, 1] - prev[:, 1] * edges[:, 0]) / (np.roll(lengths, 1) * lengths)
    if np.all(turns < -MIN_TURN_SINE):
        raise ParamConflict(
            f"corners {quad.tolist()} run counter-clockwise on screen (the "
            f"texture would be mirrored)",
            "list them top-left, top-right, "
            "bottom-right, bottom-left of the texture, clockwise on screen",
        )
    if not np.all(turns > MIN_TURN_SINE):
        raise ParamConflict(
            f"corners {quad.tolist()} are not a convex quad (crossed, "
            f"dented or with a straight corner)",
            FIX,
        )
    if signed_area(quad) < 1.0:
        raise ParamConflict(
            f"corners {quad.tolist()} are a degenerate quad (area under one pixel)", FIX
        )
    return quad


def check_manual_params(params: dict) -> None:
    """Load-time check of ``corners`` (None is allowed here and refused when the stage runs)."""
    if params.get("corners") is not None:
        check_corners(params["corners"])


@dataclass(frozen=True)
class ManualConfig(StageConfig):
    """``fitter.manual``'s parameters, typed."""

    corners: list | None
    aspect: float | None
    use_orientation: bool


class ManualFitter(Stage):
    """``fitter.manual``: see the module doc."""

    name = "fitter.manual"
    summary = "the quad from given corners (difftex run --corners), no segmentation"
    inputs = {"capture": Capture, "diffuse": Image}
    outputs = {"quad": Quad}
    products = {"quad": "corners"}
    params = (
        Param(
            "corners",
            "list",
            None,
            "x1,y1,...,x4,y4: the texture's top-left, top-right, "
            "bottom-right, bottom-left corners in reference-image pixels (clockwise on screen)",
            nullable=True,
            items="float",
        ),
        Param(
            "aspect",
            "float",
            None,
            "metric width / height of the texture; null: the quad's "
            "on the plane, through the reference orientation",
            minimum=0.01,
            maximum=100.0,
            nullable=True,
        ),
        Param(
            "use_orientation",
            "bool",
            True,
            "project from the reference frame's IMU orientation (false: fronto-parallel)",
        ),
    )
    version = "1"
    check_params = staticmethod(check_manual_params)

    def run(self, ctx, capture, diffuse):
        config = ManualConfig.from_params(ctx.params)
        if config.corners is None:
            raise StageError(
                f"{ctx.stage_id}: fitter.manual has no corners",
                capture.yaml_path,
                fix="give --corners x1,y1,...,x4,y4 or set its corners parameter",
            )
        try:
            corners = check_corners(config.corners)
        except ParamConflict as exc:
            raise StageError(f"{ctx.stage_id}: {exc}", capture.yaml_path, fix=exc.fix) from None
        h, w = diffuse.pixels.shape[:2]
        lo = -IMAGE_SIZES * np.array([w, h])
        hi = (1.0 + IMAGE_SIZES) * np.array([w, h])
        if np.any(corners < lo) or np.any(corners > hi):
            raise StageError(
                f"{ctx.stage_id}: the corners {corners.tolist()} lie more than "
                f"{IMAGE_SIZES:g} image sizes outside the {w}x{h} reference image",
                capture.yaml_path,
                fix="give --corners in reference-image pixels "
                "(frame 0 of capture.yaml unless 'reference:' says otherwise)",
            )
        K, R, source = capture_geometry(ctx, capture, (h, w))
        if config.aspect is not None:
            aspect, source = float(config.aspect), "given (aspect)"
        else:
            problem = rectangle_problem(ctx.stage_id, capture, np.ones((1, 1), bool), K, R)
            with np.errstate(all="ignore"):
                aspect = plane_aspect(corners, problem.H_inv)
            if not np.isfinite(aspect) or aspect <= 0:
                raise StageError(
                    f"{ctx.stage_id}: the corners do not project to a quad in "
                    f"front of the camera ({source})",
                    capture.yaml_path,
                    fix="set fit.aspect, or fit.use_orientation=false",
                )
        ctx.record.update(jsonable({"corners": corners, "aspect": aspect, "projection": source}))
        if ctx.debug_enabled:
            ctx.debug("quad", quad_picture(np.ones((h, w), bool), corners))
        return {
            "quad": Quad(
                corners=corners,
                aspect=aspect,
                info=jsonable({"projection": source, "manual": True, "refined": False}),
            )
        }
