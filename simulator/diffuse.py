"""The analytic diffuse pass: exact rho_d * E / pi, ray-cast per sub-pixel onto the flat scene.

A Monte Carlo diffuse render at affordable sample counts carries far more noise than a phone
sensor (MSE ~9 levels^2 at 256 spp), and the truth must not come from a noisy render. Everything
is flat and unoccluded, so the diffuse radiance at a point is exactly albedo * E / pi with E the
environment's cosine-weighted irradiance. Each pixel averages ``ss x ss`` sub-pixel rays (a box
filter over the pixel, like Mitsuba's ``box`` film); each ray hits the material plane z = 0, the
base plane z = -thickness, or nothing (sky: 0 here, the environment shows in the specular pass).
Textures are sampled bilinearly (texel centres at (i + 0.5) / W, like Mitsuba's bitmap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import Intrinsics, Pose, pixel_rays


@dataclass
class FlatScene:
    """What the diffuse pass needs: linear albedos and the irradiance."""

    size_m: tuple[float, float]
    thickness_m: float
    albedo: np.ndarray  # Ht x Wt x 3 linear RGB, row 0 = north edge
    base_albedo: np.ndarray  # (3,) linear RGB
    base_size_m: float
    irradiance: np.ndarray  # (3,) E, linear RGB
    plate: np.ndarray | None = None  # base plate print, linear RGB, centred
    plate_m: tuple[float, float] = (0.4, 0.3)


def _sample(texture: np.ndarray, tx: np.ndarray, ty: np.ndarray, border) -> np.ndarray:
    """Bilinear lookup at texture pixel coordinates (OpenCV convention)."""
    if border is None:
        return cv2.remap(
            texture,
            tx.astype(np.float32),
            ty.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return cv2.remap(
        texture,
        tx.astype(np.float32),
        ty.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=tuple(float(b) for b in border),
    )


def _plane_uv(x, y, size_m, shape):
    """Plane metres -> texture pixel coordinates of a size_m texture centred on the origin."""
    h, w = shape[:2]
    tx = (x + size_m[0] / 2) / size_m[0] * w - 0.5
    ty = (size_m[1] / 2 - y) / size_m[1] * h - 0.5
    return tx, ty


def diffuse_pass(
    scene: FlatScene, intr: Intrinsics, pose: Pose, ss: int = 3, rows_per_chunk: int = 48
) -> tuple[np.ndarray, np.ndarray]:
    """(diffuse radiance H x W x 3 float32, material coverage H x W float32 in [0, 1])."""
    out = np.zeros((intr.height, intr.width, 3), np.float32)
    cover = np.zeros((intr.height, intr.width), np.float32)
    scale = (np.asarray(scene.irradiance, np.float64) / math.pi).astype(np.float32)
    xs = ((np.arange(intr.width * ss) + 0.5) / ss - 0.5).astype(np.float32)
    c = pose.centre.astype(np.float32)
    w, h = scene.size_m
    half = scene.base_size_m / 2
    for r0 in range(0, intr.height, rows_per_chunk):
        r1 = min(intr.height, r0 + rows_per_chunk)
        ys = ((np.arange(r0 * ss, r1 * ss) + 0.5) / ss - 0.5).astype(np.float32)
        gx, gy = np.meshgrid(xs, ys)
        d = pixel_rays(intr, pose, gx, gy)
        dz = d[..., 2]
        down = dz < -1e-9
        safe = np.where(down, dz, np.float32(-1.0))
        t0 = -c[2] / safe
        x0, y0 = c[0] + t0 * d[..., 0], c[1] + t0 * d[..., 1]
        on_mat = down & (np.abs(x0) <= w / 2) & (np.abs(y0) <= h / 2)
        t1 = (-scene.thickness_m - c[2]) / safe
        x1, y1 = c[0] + t1 * d[..., 0], c[1] + t1 * d[..., 1]
        on_base = down & ~on_mat & (np.abs(x1) <= half) & (np.abs(y1) <= half)
        tx, ty = _plane_uv(x0, y0, scene.size_m, scene.albedo.shape)
        rho = _sample(scene.albedo, tx, ty, None) * on_mat[..., None]
        if scene.plate is not None:
            px, py = _plane_uv(x1, y1, scene.plate_m, scene.plate.shape)
            base = _sample(scene.plate, px, py, scene.base_albedo)
        else:
            base = scene.base_albedo.astype(np.float32)
        rho += base * on_base[..., None]
        n = r1 - r0
        # INTER_AREA with an integer factor is the exact box average of ss x ss sub-pixels
        out[r0:r1] = cv2.resize(rho, (intr.width, n), interpolation=cv2.INTER_AREA) * scale
        cover[r0:r1] = cv2.resize(
            on_mat.astype(np.float32), (intr.width, n), interpolation=cv2.INTER_AREA
        )
    return out.astype(np.float32), cover


def texture_radiance(scene: FlatScene) -> np.ndarray:
    """Diffuse radiance in texture space (the ideal pipeline output, before the camera)."""
    return (scene.albedo * (np.asarray(scene.irradiance) / math.pi)).astype(np.float32)
