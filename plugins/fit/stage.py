"""The ``fitter.annealing`` stage: the sample's rectangle, by simulated annealing of a projected
rectangle inside the segmentation mask (:mod:`.annealing`, on the model of :mod:`.rectangle`),
then a sub-pixel refinement of its edges (:mod:`.edges`).

Why a *projected* rectangle: the sample is a flat rectangle seen in perspective, so its outline in
the reference image is the image of a rectangle on the sample's plane under the plane-to-image
homography. That homography is known up to the camera's position from the reference frame's IMU
orientation and the camera intrinsics, and the position is what the rectangle's own position and
size parametrise. The search therefore has five parameters (centre, half sizes, in-plane angle),
not eight, and every candidate is a plausible view of a rectangle.

Geometry (:func:`difftex.geometry.plane_homography`): world z is the plane's normal; the camera is
placed
``fx`` units above the world origin (so that one plane unit is about one pixel near the principal
point of a fronto-parallel view); a plane point ``(X, Y)`` maps to ``K @ R_cw @ ((X, Y, 0) - C)``.
``R_cw`` (world -> OpenCV camera) is ``diag(1, -1, -1) @ R(q).T`` for the device -> world
quaternion ``q`` (Android axes: device x right, y up, z out of the screen; the back camera looks
along device -z). Without an orientation the view is taken as fronto-parallel (``q`` = identity:
phone flat, camera looking straight down).

Objective and constraint: maximise the projected area in pixels with no background pixel (mask
False) inside. The segmenter floods the background from the image border, so every background
pixel is connected to the border; a candidate inside the image then contains a background pixel
only if one lies on its outline. The test is therefore the outline alone
(:func:`.rectangle.outline_pixels`):
every pixel whose square an edge passes through (an exact grid traversal, 4-connected, so that no
background path can slip through between two outline pixels). Pixels outside the image count as
material (a
sample cut by the border ends at the image edge), but every corner must lie inside the image,
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, and in front of the camera.

Corner convention (DESIGN.md): corners are reference-image points (OpenCV: the centre of the
top-left pixel is (0, 0)) of the texture's corners (0, 0), (W, 0), (W, H), (0, H), i.e. of the
material's *edges*, clockwise on screen, corner 0 the one that makes texture "up" point up in the
image (:func:`.annealing.order_corners`). ``Quad.aspect`` is the metric width / height on the plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Image, Mask, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.geometry import camera_direction, camera_from_world, resize_transform
from difftex.params import Param, StageConfig, check_product
from difftex.stage import Stage

from ..composite.exposure import tone_curve_for
from .annealing import (
    Schedule,
    anneal_chain,
    finish_annealing,
    initial_states,
    order_corners,
    polish_state,
)
from .edges import refine_corners
from .rectangle import MIN_CAMERA_ELEVATION, RectangleProblem

#: most annealing steps of a run, restarts x iterations (the reference takes a few hundred
#: microseconds a step on a small mask: 10000 steps are seconds)
MAX_STEPS = 10_000
#: most refinement search, px either side of an edge (profiles are sampled every 0.25 px)
MAX_SEARCH_PX = 50.0

FITTER_PARAMS = (
    Param(
        "restarts",
        "int",
        7,
        "independent annealing restarts (the paper: 7)",
        minimum=1,
        maximum=1000,
    ),
    Param(
        "iterations",
        "int",
        200,
        f"annealing steps per restart (the paper: 200; restarts x iterations at most {MAX_STEPS})",
        minimum=1,
        maximum=MAX_STEPS,
    ),
    Param(
        "amplitude_start",
        "float",
        0.25,
        "first step size, relative to the rectangle's size",
        minimum=1e-6,
        maximum=1.0,
    ),
    Param("amplitude_end", "float", 0.002, "last step size, relative", minimum=1e-6, maximum=1.0),
    Param(
        "temperature_start",
        "float",
        0.01,
        "first temperature: relative area loss accepted with probability 1/e",
        minimum=1e-9,
        maximum=1.0,
    ),
    Param("temperature_end", "float", 1e-4, "last temperature", minimum=1e-9, maximum=1.0),
    Param(
        "polish",
        "bool",
        True,
        "push each edge of the best rectangle out to the constraint (bisection)",
    ),
    Param(
        "use_orientation",
        "bool",
        True,
        "project from the reference frame's IMU orientation (false: fronto-parallel)",
    ),
    Param("refine", "bool", True, "refine the corners to the image's edges, sub-pixel"),
    Param(
        "refine_quad",
        "bool",
        True,
        "before the sub-pixel profiles, fit each edge as a free line to the mask's boundary "
        "(a rectangle projected with a wrong IMU orientation misses a corner by several px, "
        "beyond refine_search_px); kept only if it takes in no background",
    ),
    Param(
        "refine_search_px",
        "float",
        3.0,
        "how far (px, for a 1280-px image; scaled with the image size) refinement looks "
        "for an edge on either side of the fitted one",
        minimum=0.5,
        maximum=MAX_SEARCH_PX,
    ),
    Param(
        "refine_retry_factor",
        "float",
        1.0,
        "an edge the refinement cannot place within refine_search_px (most profiles cross no "
        "mask edge, or the line lies beyond the search) is searched again this many times as "
        "far (1: not again); a rectangle turned by a noisy IMU orientation can lie farther "
        "inside one end of an edge, but where the mask is wrong the wider search follows it "
        "(docs/best.md)",
        minimum=1.0,
        maximum=4.0,
    ),
    Param(
        "refine_image",
        "str",
        "diffuse",
        "image whose edges the refinement finds: diffuse (the composite) or reference (the "
        "reference frame itself, unresampled: a minimum over warped frames loses the "
        "blended edge pixels to the darker side)",
        choices=("diffuse", "reference"),
    ),
    Param(
        "refine_method",
        "str",
        "gradient",
        "gradient: the directional derivative's peak; coverage: where each edge profile's "
        "area in linear radiance puts the edge (unbiased by texture at the edge and by the "
        "contrast's sign)",
        choices=("gradient", "coverage"),
    ),
    Param(
        "tone_curve",
        "str",
        "auto",
        "the images' encoding for refine_method coverage: "
        "srgb, linear, or auto (sensor block, else linear for float frames)",
        choices=("auto", "srgb", "linear"),
    ),
)


@dataclass(frozen=True)
class FitterConfig(StageConfig):
    """``fitter.annealing``'s parameters, typed (see :data:`FITTER_PARAMS`)."""

    restarts: int
    iterations: int
    amplitude_start: float
    amplitude_end: float
    temperature_start: float
    temperature_end: float
    polish: bool
    use_orientation: bool
    refine: bool
    refine_quad: bool
    refine_search_px: float
    refine_image: str
    refine_method: str
    tone_curve: str


def check_fitter_params(params: dict) -> None:
    """Load-time bound of the annealing's work: restarts x iterations steps."""
    check_product(params, ("restarts", "iterations"), MAX_STEPS, "annealing steps")


def rectangle_problem(stage_id: str, capture: Capture, mask: np.ndarray, K, R) -> RectangleProblem:
    """:meth:`RectangleProblem.create`, with a :class:`StageError` naming the intrinsics when
    the projection is not finite or singular (absurd fx, fy, cx, cy): no rectangle can be
    mapped to the image then."""
    H = None
    with np.errstate(all="ignore"):
        try:
            problem = RectangleProblem.create(mask, K, R)
            H = problem.H
        except np.linalg.LinAlgError:
            problem = None
        ok = (
            problem is not None
            and np.all(np.isfinite(problem.H))
            and np.all(np.isfinite(problem.H_inv))
        )
    if not ok:
        raise StageError(
            f"{stage_id}: the camera intrinsics give a singular plane-to-image "
            f"projection (K {np.asarray(K).tolist()}, H "
            f"{None if H is None else np.asarray(H).tolist()})",
            capture.yaml_path,
            fix="check camera fx, fy, cx and cy in capture.yaml",
        )
    return problem


def refine_search_radius(search_px: float, shape) -> float:
    """``search_px`` is meant for a 1280-pixel-wide image; the annealed quad's residual error
    grows with the image (a few pixels at 4032x3024), so the search window grows with it."""
    return float(search_px) * max(1.0, max(shape[:2]) / 1280.0)


def capture_geometry(ctx, capture: Capture, shape) -> tuple[np.ndarray, np.ndarray | None, str]:
    """(K scaled to ``shape``, R_cam_from_world or None, where the rotation came from)."""
    K = capture.intrinsics().matrix()
    h, w = shape[:2]
    if (w, h) != (capture.width, capture.height):
        K = resize_transform((capture.width, capture.height), (w, h)) @ K
    q = capture.frames[capture.reference].orientation
    if not ctx.params.get("use_orientation", True):
        return K, None, "fronto-parallel (use_orientation: false)"
    if q is None:
        return K, None, "fronto-parallel (the reference frame has no orientation)"
    elevation = float(camera_direction(q)[2])
    if elevation < MIN_CAMERA_ELEVATION:
        degrees = math.degrees(math.asin(max(-1.0, min(1.0, elevation))))
        ctx.warn(
            f"the reference orientation puts the camera {degrees:.0f} degrees above the "
            "plane; fitting fronto-parallel instead"
        )
        return K, None, f"fronto-parallel (camera elevation {elevation:.2f} too low)"
    return K, camera_from_world(q), "reference frame orientation"


def edge_source(ctx, capture: Capture, diffuse: Image) -> tuple[np.ndarray, dict, str]:
    """(image, :func:`refine_corners` options, what it is) for the edge refinement: the
    diffuse image or, with ``refine_image: reference``, the reference frame (the diffuse
    image if that cannot be read or has another size, with a warning), and for
    ``refine_method: coverage`` the decoding to linear radiance."""
    p = ctx.params
    image, source = diffuse.pixels, "diffuse"
    if p.get("refine_image", "diffuse") == "reference":
        frame, reason = capture.try_load(capture.reference)
        if frame is None:
            ctx.warn(f"cannot read the reference frame ({reason}); refining on the diffuse image")
        elif frame.shape[:2] != image.shape[:2]:
            ctx.warn(
                f"the reference frame is {frame.shape[1]}x{frame.shape[0]}, the diffuse "
                f"image {image.shape[1]}x{image.shape[0]}; refining on the diffuse image"
            )
        else:
            image, source = frame, "reference frame"
    options = {
        "method": p.get("refine_method", "gradient"),
        "quad": p.get("refine_quad", True),
        "retry_factor": float(p.get("refine_retry_factor", 1.0)),
    }
    if options["method"] == "coverage":
        tone = tone_curve_for(capture.metadata, capture.bit_depth, p.get("tone_curve", "auto"))
        options["to_linear"] = tone.to_linear
        source += f", {tone.name} decoded"
    return image, options, source


def schedule_from(params) -> Schedule:
    """The annealing schedule of a stage's params (a dict or a :class:`FitterConfig`)."""
    config = params if isinstance(params, FitterConfig) else FitterConfig.from_params(params)
    return Schedule(
        int(config.iterations),
        float(config.amplitude_start),
        float(config.amplitude_end),
        float(config.temperature_start),
        float(config.temperature_end),
    )


def quad_picture(mask, corners, start_corners=()) -> np.ndarray:
    """The mask (grey) with the fitted quad (green, corner 0 red): the paper's Figure 4."""
    pic = np.where(np.asarray(mask)[..., None], 170, 40).astype(np.uint8).repeat(3, axis=2)
    shift = 4
    for sc in start_corners:
        pts = np.round(np.asarray(sc) * (1 << shift)).astype(np.int32)
        cv2.polylines(pic, [pts], True, (200, 120, 0), 1, cv2.LINE_AA, shift)
    if corners is not None:
        pts = np.round(np.asarray(corners) * (1 << shift)).astype(np.int32)
        thick = max(1, int(round(max(mask.shape) / 400)))
        cv2.polylines(pic, [pts], True, (0, 220, 0), thick, cv2.LINE_AA, shift)
        cv2.circle(
            pic,
            tuple(int(v) for v in pts[0]),
            4 * thick << shift,
            (0, 0, 255),
            thick,
            cv2.LINE_AA,
            shift,
        )
    return pic


class AnnealingFitter(Stage):
    """``fitter.annealing``: the reference (numpy) rectangle fitter; see the module doc."""

    name = "fitter.annealing"
    summary = "largest projected rectangle inside the mask (simulated annealing), edges refined"
    inputs = {"capture": Capture, "diffuse": Image, "mask": Mask}
    outputs = {"quad": Quad}
    products = {"quad": "corners"}
    params = FITTER_PARAMS
    version = "1"
    check_params = staticmethod(check_fitter_params)

    def run(self, ctx, capture, diffuse, mask):
        m = np.asarray(mask.mask, dtype=bool)
        if diffuse.pixels.shape[:2] != m.shape:
            raise StageError(
                f"{ctx.stage_id}: the mask is {m.shape[1]}x{m.shape[0]} but the "
                f"diffuse image is {diffuse.pixels.shape[1]}x"
                f"{diffuse.pixels.shape[0]}",
                capture.yaml_path,
                fix="give the fitter the segmenter's mask of this diffuse image",
            )
        K, R, source = capture_geometry(ctx, capture, m.shape)
        ctx.record["projection"] = source
        problem = rectangle_problem(ctx.stage_id, capture, m, K, R)
        starts = self.initial_states(ctx, problem)
        results = self.anneal(ctx, problem, starts)
        return {"quad": self.finish(ctx, capture, diffuse, problem, starts, results)}

    def initial_states(self, ctx, problem):
        """:func:`initial_states` (overridden by the OpenCL fitter)."""
        return initial_states(problem, int(ctx.params["restarts"]), ctx.rng)

    def start_areas(self, problem, starts):
        """The starts' areas for the record (None: :func:`finish_annealing` evaluates them)."""
        return None

    def refine(self, image, problem, corners, search, **options):
        """:func:`refine_corners` of ``image`` (overridden by the OpenCL fitter)."""
        return refine_corners(image, problem.mask, corners, search, **options)

    def anneal(self, ctx, problem, starts):
        """Per restart (state, area, acceptance) or None (overridden by the OpenCL fitter)."""
        sched = schedule_from(ctx.params)
        return [
            None if s is None else anneal_chain(problem, s, sched, ctx.rng)
            for s in ctx.progress(starts, len(starts), f"{ctx.stage_id}: annealing")
        ]

    def polish(self, ctx, problem, state):
        """:func:`polish_state` (overridden by the OpenCL fitter)."""
        return polish_state(problem, state)

    def finish(self, ctx, capture, diffuse, problem, starts, results) -> Quad:
        polisher = (lambda s: self.polish(ctx, problem, s)) if ctx.params["polish"] else False
        corners, area, info = finish_annealing(
            problem, starts, results, polisher, self.start_areas(problem, starts)
        )
        ctx.record.update(
            jsonable(
                {
                    k: info[k]
                    for k in (
                        "restart_areas",
                        "acceptance",
                        "start_areas",
                        "annealed_area",
                        "polished_area",
                    )
                    if k in info
                }
            )
        )
        if corners is None:
            ctx.debug("quad", quad_picture(problem.mask, None))
            raise StageError(
                f"{ctx.stage_id}: no rectangle fits inside the sample mask (the mask "
                f"covers {problem.mask.mean():.1%} of the image)",
                capture.yaml_path,
                fix="check the segmenter's mask (debug picture) or relax its threshold",
            )
        ctx.record["area_px"] = area
        ctx.record["annealed_corners"] = corners.tolist()
        config = FitterConfig.from_params(ctx.params)
        if config.refine:
            corners, aspect, refine_info = self.refine_edges(
                ctx, capture, diffuse, problem, corners, config
            )
        else:
            ctx.record["refine"] = {"moved": False, "skipped": "refine: false"}
            aspect, refine_info = info["aspect"], None
        ctx.record["corners"] = corners.tolist()
        ctx.record["aspect"] = aspect
        if ctx.debug_enabled:
            start_quads = [problem.image_corners(s)[0] for s in starts if s is not None]
            ctx.debug("quad", quad_picture(problem.mask, corners, start_quads))
        return Quad(
            corners=corners,
            aspect=aspect,
            info=jsonable(
                {
                    "area_px": area,
                    "projection": ctx.record["projection"],
                    "refined": refine_info is not None,
                }
            ),
        )

    def refine_edges(self, ctx, capture, diffuse, problem, corners, config: FitterConfig):
        """(corners, aspect, refinement info): the annealed corners moved onto the image's
        edges (:meth:`refine`), ordered; what moved is recorded."""
        search = refine_search_radius(config.refine_search_px, problem.mask.shape)
        image, options, source = edge_source(ctx, capture, diffuse)
        refined, refine_info = self.refine(image, problem, corners, search, **options)
        refine_info["search_px"] = round(search, 3)
        refine_info["image"] = source
        refine_info["method"] = options["method"]
        moved = float(np.abs(refined - corners).max())
        ctx.record["refine"] = jsonable(
            refine_info | {"moved": moved > 1e-6, "max_move_px": round(moved, 4)}
        )
        corners, aspect = order_corners(refined, problem.H_inv)
        return corners, aspect, refine_info
