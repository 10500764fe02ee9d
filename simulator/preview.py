"""``preview.png`` (``difftex run --preview``): the extracted material rendered by Mitsuba, so a
user sees the material under light, not only its texture.

Reached through the ``difftex.previewers`` entry point (``preview``), which the framework loads
only when a preview is asked for; it never imports Mitsuba itself. A quad of the sample's size
with the linear texture as its Lambertian albedo, under the simulator's default ``studio``
environment (three softboxes; the light the sample captures are simulated under), seen from
25 degrees off the normal from the south (the texture's bottom edge nearest, as a person looks at
a sample on a table), 256 px wide, at low spp (a preview, not a measurement). The variant is the
simulator's choice (:func:`mitsuba_render.choose_variant`: llvm where it works, else
scalar_rgb; ``DIFFTEX_MITSUBA_VARIANT`` overrides). Exposure is automatic (the 99.5th
percentile of the material at 0.9) and the result sRGB-encoded. Deterministic (fixed seed).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from . import mitsuba_render
from .colour import linear_to_srgb
from .environment import EnvironmentSpec, radiance_map
from .geometry import Intrinsics, look_at

WIDTH, HEIGHT = 256, 192
SPP = 32
HFOV_DEG = 40.0
TILT_DEG = 25.0
#: the albedo texture handed to Mitsuba is at most this many texels a side (a 256 px preview
#: shows no more)
MAX_ALBEDO_SIDE = 512
ENV_RESOLUTION = 256


def _albedo(linear_bgr: np.ndarray) -> np.ndarray:
    h, w = linear_bgr.shape[:2]
    scale = min(1.0, MAX_ALBEDO_SIDE / max(h, w))
    img = np.asarray(linear_bgr, dtype=np.float32)
    if scale < 1.0:
        img = cv2.resize(
            img,
            (max(int(round(w * scale)), 1), max(int(round(h * scale)), 1)),
            interpolation=cv2.INTER_AREA,
        )
    return np.ascontiguousarray(np.clip(img[..., ::-1], 0.0, 1.0))  # RGB for Mitsuba


def render_preview(
    linear_bgr: np.ndarray,
    size_m,
    width: int = WIDTH,
    height: int = HEIGHT,
    spp: int = SPP,
    seed: int = 0,
) -> np.ndarray:
    """A ``width x height`` sRGB BGR picture (float32 in [0, 1]) of the material: the linear
    texture ``linear_bgr`` (H x W x 3) on a ``size_m = (w, h)`` metre quad (module doc)."""
    w_m, h_m = float(size_m[0]), float(size_m[1])
    spec = EnvironmentSpec(type="studio", resolution=ENV_RESOLUTION)
    variant = mitsuba_render.choose_variant("auto")
    intr = Intrinsics.from_fov(width, height, HFOV_DEG)
    # far enough that the quad's larger extent fills about 80 % of the view
    half = math.tan(math.radians(HFOV_DEG) / 2)
    distance = max(0.625 * w_m / half, 0.625 * h_m / (half * height / width))
    tilt = math.radians(TILT_DEG)
    pose = look_at(
        [0.0, -distance * math.sin(tilt), distance * math.cos(tilt)], [0, 0, 0], [0.0, 1.0, 0.0]
    )
    with mitsuba_render.LOCK:
        mi = mitsuba_render.mitsuba(variant)
        scene = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 2, "hide_emitters": True},
            "environment": {
                "type": "envmap",
                "bitmap": mi.Bitmap(np.ascontiguousarray(radiance_map(spec))),
                "to_world": mitsuba_render._transform(
                    mi, mitsuba_render.env_to_world(spec.rotation_deg)
                ),
            },
            "material": {
                "type": "rectangle",
                "bsdf": mitsuba_render.diffuse_bsdf(mi, _albedo(linear_bgr)),
                "to_world": mitsuba_render._transform(
                    mi, mitsuba_render._scale_translate(w_m / 2, h_m / 2, 0.0)
                ),
            },
        }
        image = mitsuba_render.Renderer(variant, scene).render(intr, pose, spp, seed)
    rgb = np.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0)
    lit = rgb[rgb.max(axis=2) > 0]
    level = float(np.percentile(lit, 99.5)) if lit.size else 1.0
    exposed = rgb * np.float32(0.9 / level if level > 0 else 1.0)
    return np.ascontiguousarray(
        linear_to_srgb(np.clip(exposed, 0.0, 1.0))[..., ::-1], dtype=np.float32
    )
