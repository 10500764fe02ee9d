"""Environment lighting as an equirectangular (lat-long) radiance map, and its irradiance.

One map is both what Mitsuba renders the specular pass with and what the analytic diffuse pass
integrates, so the two passes see the same light. Map layout follows Mitsuba's ``envmap``:
column u = (j + 0.5) / W is the azimuth phi = 2 pi u, row v = (i + 0.5) / H the polar angle
theta = pi v. With the Y-up -> Z-up rotation Mitsuba needs (rotate x by 90 degrees), a map pixel
looks along world ``(sin phi sin theta, cos phi sin theta, cos theta)``: phi is the compass
bearing (0 north, 90 east), theta the angle from the zenith. ``rotation_deg`` then turns the whole
environment clockwise seen from above (a bearing b becomes b + rotation).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

PROCEDURAL = ("studio", "overcast", "sun")


@dataclass
class Softbox:
    azimuth_deg: float
    elevation_deg: float
    width_deg: float
    height_deg: float
    radiance: list


@dataclass
class EnvironmentSpec:
    type: str = "studio"
    file: Path | None = None
    rotation_deg: float = 0.0
    intensity: float = 1.0
    resolution: int = 1024  # procedural map width (height = width / 2)
    ambient: list = field(default_factory=lambda: [0.04, 0.04, 0.045])
    ground: list = field(default_factory=lambda: [0.03, 0.03, 0.03])
    softboxes: list = field(default_factory=list)
    zenith_radiance: float = 1.0  # overcast
    sky: list = field(default_factory=lambda: [0.35, 0.5, 0.8])  # sun: sky radiance at zenith
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 45.0
    sun_radius_deg: float = 0.6
    sun_irradiance: list = field(default_factory=lambda: [14.0, 13.0, 12.0])  # at normal incidence


DEFAULT_SOFTBOXES = [
    Softbox(40.0, 50.0, 32.0, 22.0, [9.0, 9.0, 9.0]),
    Softbox(215.0, 35.0, 40.0, 26.0, [3.0, 3.0, 3.2]),
    Softbox(300.0, 75.0, 18.0, 18.0, [5.0, 5.0, 5.0]),
]


def map_directions(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) of every map pixel centre, each H x W."""
    theta = (np.arange(height) + 0.5) / height * math.pi
    phi = (np.arange(width) + 0.5) / width * 2 * math.pi
    return np.meshgrid(theta, phi, indexing="ij")


def _angle_diff(a, b):
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def _smooth_box(d, half, soft):
    return np.clip((half - np.abs(d)) / soft + 0.5, 0, 1)


def _studio(spec: EnvironmentSpec) -> np.ndarray:
    w = spec.resolution
    h = w // 2
    theta, phi = map_directions(h, w)
    up = np.cos(theta)
    env = np.where(
        up[..., None] > 0,
        np.asarray(spec.ambient) * (0.6 + 0.4 * up[..., None]),
        np.asarray(spec.ground),
    )
    soft = math.radians(1.0)
    elev = math.pi / 2 - theta
    for box in spec.softboxes or DEFAULT_SOFTBOXES:
        el0 = math.radians(box.elevation_deg)
        d_az = _angle_diff(phi, math.radians(box.azimuth_deg)) * np.cos(elev)
        m = _smooth_box(d_az, math.radians(box.width_deg) / 2, soft) * _smooth_box(
            elev - el0, math.radians(box.height_deg) / 2, soft
        )
        env = env + m[..., None] * np.asarray(box.radiance, float)
    return env


def _overcast(spec: EnvironmentSpec) -> np.ndarray:
    """CIE standard overcast sky: L(theta) = Lz (1 + 2 cos theta) / 3, grey ground below."""
    w = spec.resolution
    theta, _ = map_directions(w // 2, w)
    up = np.cos(theta)
    sky = spec.zenith_radiance * (1 + 2 * np.clip(up, 0, 1)) / 3
    env = np.where(
        up[..., None] > 0, sky[..., None] * np.array([0.97, 1.0, 1.04]), np.asarray(spec.ground)
    )
    return env


def _sun(spec: EnvironmentSpec) -> np.ndarray:
    """Clear sky (brighter towards the horizon) plus a tiny, very bright sun disk."""
    w = spec.resolution
    h = w // 2
    theta, phi = map_directions(h, w)
    up = np.cos(theta)
    sky = np.asarray(spec.sky, float) * (0.55 + 0.45 * (1 - np.clip(up, 0, 1)) ** 2)[..., None]
    env = np.where(up[..., None] > 0, sky, np.asarray(spec.ground))
    sun = sun_direction(spec, rotated=False)
    dirs = np.stack([np.sin(phi) * np.sin(theta), np.cos(phi) * np.sin(theta), up], axis=-1)
    dist = np.arccos(np.clip(dirs @ sun, -1, 1))
    radius = math.radians(spec.sun_radius_deg)
    pixel = math.pi / h
    coverage = np.clip((radius - dist) / pixel + 0.5, 0, 1)
    solid = math.pi * radius**2
    env = env + coverage[..., None] * (np.asarray(spec.sun_irradiance, float) / solid)
    return env


def sun_direction(spec: EnvironmentSpec, rotated: bool = True) -> np.ndarray:
    """World direction towards the sun of a ``sun`` environment."""
    az = math.radians(spec.sun_azimuth_deg + (spec.rotation_deg if rotated else 0.0))
    el = math.radians(spec.sun_elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def load_hdr(path: Path) -> np.ndarray:
    """An .hdr/.exr lat-long map as float RGB."""
    if path.suffix.lower() == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3:
        raise ValueError(f"cannot read environment map {path}")
    return np.ascontiguousarray(img[..., :3][..., ::-1].astype(np.float32))


def radiance_map(spec: EnvironmentSpec) -> np.ndarray:
    """The environment as an H x W x 3 float32 RGB map (before ``rotation_deg``)."""
    if spec.type == "hdr":
        env = load_hdr(spec.file).astype(np.float64)
    else:
        env = {"studio": _studio, "overcast": _overcast, "sun": _sun}[spec.type](spec)
    return np.ascontiguousarray(np.clip(env * spec.intensity, 0, None), dtype=np.float32)


def irradiance(env: np.ndarray) -> np.ndarray:
    """Irradiance (RGB) on the plane z = 0 with normal +z, no occlusion.

    The cosine-weighted integral E = sum L cos(theta) dOmega over the upper hemisphere, with
    dOmega = sin(theta) dtheta dphi per map pixel (midpoint rule). Yaw rotation leaves it
    unchanged.
    """
    h, w = env.shape[:2]
    theta = (np.arange(h) + 0.5) / h * math.pi
    weight = np.clip(np.cos(theta), 0, None) * np.sin(theta) * (math.pi / h) * (2 * math.pi / w)
    return (env.astype(np.float64).sum(axis=1) * weight[:, None]).sum(axis=0)


def brightest_direction(env: np.ndarray, rotation_deg: float) -> np.ndarray:
    """World direction of the brightest upper-hemisphere pixel (the sun, the key light)."""
    h, w = env.shape[:2]
    lum = env[: h // 2].astype(np.float64).sum(axis=2)
    i, j = np.unravel_index(int(np.argmax(lum)), lum.shape)
    theta = (i + 0.5) / h * math.pi
    phi = (j + 0.5) / w * 2 * math.pi + math.radians(rotation_deg)
    return np.array(
        [math.sin(phi) * math.sin(theta), math.cos(phi) * math.sin(theta), math.cos(theta)]
    )
