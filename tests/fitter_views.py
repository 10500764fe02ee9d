"""Synthetic views of known rectangles for the fitter tests (tests/test_fitter.py,
tests/test_opencl_fitter.py).

A view is a metric rectangle on the world plane z = 0 seen by a camera with known intrinsics and
orientation (Android convention); the mask holds the pixels whose centres lie inside the projected
rectangle (minus an optional notch), the diffuse image is the material's texture over a
background, anti-aliased by 4 x 4 supersampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import yaml

from difftex.artifacts import Image, Mask
from difftex.capture import open_capture
from difftex.geometry import camera_direction, camera_from_world
from difftex.metrics import best_corner_shift, quad_mask
from difftex.plugins.composite.exposure import linear_to_srgb
from difftex.plugins.fit.rectangle import signed_area
from difftex.plugins.fit.stage import AnnealingFitter
from difftex.stage import StageContext

SIZE = (320, 240)
BACKGROUND = (0.15, 0.2, 0.25)


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def view_quaternion(tilt_deg=0.0, yaw_deg=0.0):
    """Device -> world: turned by ``yaw`` about the vertical, then tilted about device x."""
    t, y = math.radians(tilt_deg) / 2, math.radians(yaw_deg) / 2
    return quat_mul([math.cos(y), 0, 0, math.sin(y)], [math.cos(t), math.sin(t), 0, 0])


def perturbed(q, degrees, seed=0):
    axis = np.random.default_rng(seed).normal(size=3)
    axis /= np.linalg.norm(axis)
    h = math.radians(degrees) / 2
    return quat_mul(q, np.concatenate([[math.cos(h)], math.sin(h) * axis]))


@dataclass
class View:
    K: np.ndarray
    q: np.ndarray
    corners: np.ndarray  # true material corners, clockwise on screen
    image: np.ndarray
    mask: np.ndarray
    rect_m: tuple
    project: object  # world (N, 2) plane points -> image (N, 2)
    expected: np.ndarray  # the largest rectangle inside the mask (the notch trimmed off)


def _coverage(shape, polygon, ss=4):
    h, w = shape
    big = quad_mask((h * ss, w * ss), (np.asarray(polygon) + 0.5) * ss - 0.5)
    return big


def make_view(
    tilt=0.0,
    yaw=0.0,
    angle=0.0,
    centre=(0.0, 0.0),
    rect=(0.2, 0.15),
    distance=0.5,
    f=300.0,
    size=SIZE,
    notch=None,
    seed=0,
) -> View:
    """``notch = (x0, x1, depth)``: background cut into the rectangle's +y side between plane
    offsets x0..x1 (metres, along the side) to ``depth`` metres."""
    w, h = size
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    q = view_quaternion(tilt, yaw)
    R, C = camera_from_world(q), distance * camera_direction(q)
    ca, sa = math.cos(angle), math.sin(angle)

    def to_world(local):
        local = np.asarray(local, np.float64)
        return np.column_stack(
            [
                centre[0] + ca * local[:, 0] - sa * local[:, 1],
                centre[1] + sa * local[:, 0] + ca * local[:, 1],
            ]
        )

    def project(world):
        pts = np.column_stack([world, np.zeros(len(world))])
        cam = (pts - C) @ R.T @ K.T
        return cam[:, :2] / cam[:, 2:3]

    def clockwise(c):
        return c[[0, 3, 2, 1]] if signed_area(c) < 0 else c

    a, b = rect[0] / 2, rect[1] / 2
    corners = clockwise(project(to_world([[-a, b], [a, b], [a, -b], [-a, -b]])))
    expected = corners
    big = _coverage((h, w), corners)
    mask = quad_mask((h, w), corners)
    if notch is not None:
        x0, x1, depth = notch
        cut = project(to_world([[x0, b + 0.02], [x1, b + 0.02], [x1, b - depth], [x0, b - depth]]))
        big &= ~_coverage((h, w), cut)
        mask &= ~quad_mask((h, w), cut)
        # a notch wide enough that trimming the side beats going round it
        expected = clockwise(
            project(to_world([[-a, b - depth], [a, b - depth], [a, -b], [-a, -b]]))
        )
    cov = cv2.resize(big.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)[..., None]
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 2.0)
    tex = np.clip(0.55 + (tex - tex.mean()) * 1.2, 0, 1)
    image = np.asarray(BACKGROUND, np.float32) * (1 - cov) + tex * cov
    return View(K, q, corners, image.astype(np.float32), mask, rect, project, expected)


def srgb_view(view: View, material=0.6, background=0.02) -> np.ndarray:
    """The view's rectangle as a phone stores it: a plain ``material`` sample on a
    ``background`` table (linear), blended by coverage in linear radiance, sRGB-encoded."""
    h, w = view.mask.shape
    cov = cv2.resize(
        _coverage((h, w), view.corners).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA
    )[..., None]
    colour = np.full(3, material, np.float32)
    return linear_to_srgb(np.float32(background) * (1 - cov) + colour * cov)


def write_view_capture(root, view: View, orientation=True):
    root.mkdir(parents=True, exist_ok=True)
    (root / "frames").mkdir(exist_ok=True)
    cv2.imwrite(
        str(root / "frames/0000.png"), np.clip(np.rint(view.image * 255), 0, 255).astype(np.uint8)
    )
    h, w = view.mask.shape
    frame = {"image": "frames/0000.png"}
    if orientation is True:
        frame["orientation"] = [float(v) for v in view.q]
    elif orientation is not None and orientation is not False:
        frame["orientation"] = [float(v) for v in orientation]
    doc = {
        "difftex_capture": 1,
        "frames": [frame],
        "camera": {
            "width": w,
            "height": h,
            "fx": float(view.K[0, 0]),
            "fy": float(view.K[1, 1]),
            "cx": float(view.K[0, 2]),
            "cy": float(view.K[1, 2]),
        },
    }
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return open_capture(root)


def fit(
    tmp_path, view: View, stage_cls=AnnealingFitter, orientation=True, seed=0, debug=None, **params
):
    capture = write_view_capture(tmp_path / "cap", view, orientation)
    ctx = StageContext("fit", stage_cls.defaults() | params, seed=seed, debug_writer=debug)
    out = stage_cls().run(ctx, capture=capture, diffuse=Image(view.image), mask=Mask(view.mask))
    return out["quad"], ctx


def corner_distances(corners, truth):
    shift, _ = best_corner_shift(corners, truth)
    return np.linalg.norm(np.asarray(corners) - np.roll(truth, -shift, axis=0), axis=1), shift


def eroded_minimum(image: np.ndarray) -> np.ndarray:
    """What a per-pixel minimum over resampled frames does to a bright sample's outline: each
    warped frame's edge is blurred, and the minimum keeps the darker, table side of each."""
    return np.minimum(image, cv2.GaussianBlur(image, (0, 0), 1.2))


def reference_frame_refinement(tmp_path, stage_cls, **extra):
    """Fit a view whose diffuse image's outline shrank (:func:`eroded_minimum`) while the
    capture's reference frame is exact, with the default refinement and with ``refine_image:
    reference, refine_method: coverage``: {name: (corner distances, refine record)}."""
    view = make_view(tilt=40, yaw=25, angle=-0.2)
    sharp = srgb_view(view)
    capture = write_view_capture(tmp_path / "cap", View(**{**view.__dict__, "image": sharp}))
    diffuse = Image(eroded_minimum(sharp))
    results = {}
    for key, params in (
        ("default", {}),
        ("reference", {"refine_image": "reference", "refine_method": "coverage"}),
    ):
        ctx = StageContext("fit", stage_cls.defaults() | extra | params, seed=0)
        quad = stage_cls().run(ctx, capture=capture, diffuse=diffuse, mask=Mask(view.mask))["quad"]
        results[key] = (corner_distances(quad.corners, view.corners)[0], ctx.record["refine"])
    return results
