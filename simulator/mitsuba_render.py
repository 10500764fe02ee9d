"""Everything that touches Mitsuba 3: variant choice, the scene dictionary, and the passes.

Only the specular pass is rendered for frames (the diffuse pass is analytic, see
:mod:`difftex.simulator.diffuse`). The specular BSDF is Mitsuba's ``roughconductor`` (GGX): with
``eta = ior, k = 0`` its Fresnel term is exactly a dielectric interface's reflection, i.e. a clear
coat with nothing under it; with a ``material`` name it is a metal. It takes per-texel roughness
(``alpha``) and strength (``specular_reflectance``) textures, so two materials side by side or a
roughness map need no BSDF blending. Mitsuba has no additive BSDF, hence separate passes.

The llvm variant needs libLLVM >= 16; with only 14/15 the first kernel aborts the *process*
("LLVM ERROR: Cannot select"), so it is probed in a subprocess once per process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from functools import cache

import numpy as np

from difftex.errors import DifftexError

from .geometry import Intrinsics, Pose
from .scene import SpecularSpec

_PROBE = """
import mitsuba as mi
mi.set_variant('llvm_ad_rgb')
scene = mi.load_dict({'type': 'scene', 'i': {'type': 'path'}, 'e': {'type': 'constant'},
    'r': {'type': 'rectangle', 'bsdf': {'type': 'roughconductor'}},
    's': {'type': 'perspective', 'to_world': mi.ScalarTransform4f().translate([0, 0, 3]),
          'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}}})
img = mi.render(scene, spp=2)
print('ok', float(img.numpy().mean()) >= 0)
"""


#: Mitsuba/Dr.Jit state is process-global: concurrent scene loads and renders from two threads
#: crash the llvm variant, so every use in this process holds this lock.
LOCK = threading.RLock()


@cache
def llvm_works() -> bool:
    """True if Mitsuba's llvm_ad_rgb variant renders in a child process."""
    try:
        res = subprocess.run(
            [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=180
        )
    except (subprocess.TimeoutExpired, OSError):
        return False
    return res.returncode == 0 and "ok True" in res.stdout


def choose_variant(requested: str = "auto") -> str:
    """``llvm_ad_rgb`` when it works, else ``scalar_rgb``; DIFFTEX_MITSUBA_VARIANT overrides."""
    requested = os.environ.get("DIFFTEX_MITSUBA_VARIANT", requested) or "auto"
    if requested not in ("auto", "scalar_rgb", "llvm_ad_rgb"):
        raise DifftexError(
            f"unknown Mitsuba variant {requested!r}",
            "DIFFTEX_MITSUBA_VARIANT",
            fix="use auto, scalar_rgb or llvm_ad_rgb",
        )
    if requested == "scalar_rgb":
        return requested
    if llvm_works():
        return "llvm_ad_rgb"
    if requested == "llvm_ad_rgb":
        raise DifftexError(
            "Mitsuba's llvm_ad_rgb variant does not run here (needs libLLVM >= 16)",
            "render.variant",
            fix="install libllvm16+ or use variant: auto",
        )
    return "scalar_rgb"


def mitsuba(variant: str):
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


def version() -> str:
    import mitsuba as mi

    return mi.__version__


def _transform(mi, m: np.ndarray):
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def _scale_translate(sx, sy, z) -> np.ndarray:
    return np.array([[sx, 0, 0, 0], [0, sy, 0, 0], [0, 0, 1, z], [0, 0, 0, 1.0]])


def env_to_world(rotation_deg: float) -> np.ndarray:
    """Mitsuba envmap frame (Y up) -> world (Z up), then ``rotation_deg`` clockwise from above."""
    a = np.radians(-rotation_deg)
    rz = np.array(
        [[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]
    )
    rx = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    return rz @ rx


def _bitmap_texture(mi, image: np.ndarray, filter_type="bilinear"):
    """A texture whose image row 0 is the material's north edge (Mitsuba puts row 0 at v = 0,
    the rectangle's local -y edge, so the image is flipped)."""
    data = np.ascontiguousarray(np.flipud(image).astype(np.float32))
    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(data),
        "raw": True,
        "filter_type": filter_type,
        "wrap_mode": "clamp",
    }


def specular_bsdf(mi, spec: SpecularSpec, roughness=None, strength=None) -> dict:
    """roughconductor dict; ``roughness``/``strength`` are optional per-texel maps (H x W)."""
    bsdf = {"type": "roughconductor", "distribution": "ggx"}
    bsdf["alpha"] = spec.roughness if roughness is None else _bitmap_texture(mi, roughness)
    if strength is not None:
        bsdf["specular_reflectance"] = _bitmap_texture(
            mi, np.repeat(strength[..., None], 3, axis=2)
        )
    elif spec.strength <= 1.0:
        bsdf["specular_reflectance"] = {"type": "rgb", "value": [spec.strength] * 3}
    else:  # Mitsuba refuses an RGB reflectance above 1; a uniform spectrum scales the same
        bsdf["specular_reflectance"] = {"type": "uniform", "value": spec.strength}
    if spec.type == "dielectric":
        bsdf["eta"] = spec.ior
        bsdf["k"] = 0.0
    else:
        bsdf["material"] = spec.metal
    return bsdf


def scene_dict(
    mi,
    env_map: np.ndarray,
    rotation_deg: float,
    size_m,
    thickness_m: float,
    base_size_m: float,
    material_bsdf: dict,
    base_bsdf: dict,
    max_depth: int = 2,
):
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": False},
        "environment": {
            "type": "envmap",
            "bitmap": mi.Bitmap(np.ascontiguousarray(env_map)),
            "to_world": _transform(mi, env_to_world(rotation_deg)),
        },
        "material": {
            "type": "rectangle",
            "bsdf": material_bsdf,
            "to_world": _transform(mi, _scale_translate(size_m[0] / 2, size_m[1] / 2, 0.0)),
        },
        "base": {
            "type": "rectangle",
            "bsdf": base_bsdf,
            "to_world": _transform(
                mi, _scale_translate(base_size_m / 2, base_size_m / 2, -thickness_m)
            ),
        },
    }


def sensor_dict(mi, intr: Intrinsics, pose: Pose, spp: int) -> dict:
    """A Mitsuba perspective camera equal to the OpenCV pinhole ``intr`` at ``pose``.

    Mitsuba's camera looks along local +z with +x to the *left* and +y up, so its to_world is the
    OpenCV camera-to-world with x and y negated. Mitsuba measures the principal point offset in
    film widths/heights from the film centre, positive towards the left/top.
    """
    if abs(intr.fx - intr.fy) > 1e-6 * intr.fx:
        raise DifftexError(
            "Mitsuba's pinhole needs square pixels (fx == fy)",
            "camera.fx",
            fix="use one focal length",
        )
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    return {
        "type": "perspective",
        "fov": intr.hfov_deg(),
        "fov_axis": "x",
        "principal_point_offset_x": (intr.width / 2 - 0.5 - intr.cx) / intr.width,
        "principal_point_offset_y": (intr.height / 2 - 0.5 - intr.cy) / intr.height,
        "near_clip": 1e-3,
        "far_clip": 1e4,
        "to_world": _transform(mi, pose.camera_to_world() @ flip),
        "film": {
            "type": "hdrfilm",
            "width": intr.width,
            "height": intr.height,
            "pixel_format": "rgb",
            "rfilter": {"type": "box"},
            "sample_border": False,
        },
        "sampler": {"type": "independent", "sample_count": spp},
    }


class Renderer:
    """A loaded Mitsuba scene; :meth:`render` gives linear RGB (H x W x 3 float32)."""

    def __init__(self, variant: str, scene: dict):
        self.variant = variant
        with LOCK:
            self.mi = mitsuba(variant)
            self.scene = self.mi.load_dict(scene)

    def render(self, intr: Intrinsics, pose: Pose, spp: int, seed: int) -> np.ndarray:
        mi = self.mi
        with LOCK:
            mitsuba(self.variant)
            sensor = mi.load_dict(sensor_dict(mi, intr, pose, spp))
            image = mi.render(self.scene, sensor=sensor, spp=spp, seed=seed & 0x7FFFFFFF)
        return np.array(image, dtype=np.float32).reshape(intr.height, intr.width, 3)

    def ray(self, intr: Intrinsics, pose: Pose, x: float, y: float) -> np.ndarray:
        """Direction of the Mitsuba camera ray through OpenCV pixel (x, y) (for tests)."""
        mi = self.mi
        sensor = mi.load_dict(sensor_dict(mi, intr, pose, 1))
        pos = mi.Point2f((x + 0.5) / intr.width, (y + 0.5) / intr.height)
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        return np.array(ray.d, dtype=np.float64).reshape(3)


def diffuse_bsdf(mi, albedo: np.ndarray | None = None, constant=None) -> dict:
    """Lambertian BSDF with a linear albedo texture (or constant), for checking the analytic
    diffuse pass against a Mitsuba render."""
    if albedo is not None:
        return {"type": "diffuse", "reflectance": _bitmap_texture(mi, albedo)}
    return {
        "type": "diffuse",
        "reflectance": {"type": "rgb", "value": [float(c) for c in constant]},
    }
