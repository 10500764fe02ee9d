"""Camera trajectory: a reference frame nearly parallel above the sample, then frames spread
over the hemisphere, each keeping the whole sample in view; and the phone's IMU readings.

The photographer walks around the table: azimuths are stratified in walking order, elevations
stratified in a shuffled order, and each camera's image-up points away from the photographer
(the horizontal direction from camera to sample), as when holding a phone over a table, plus a
random roll. A frame that would cut the sample off backs away along its viewing ray until the
sample's corners sit ``margin_px`` inside the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from difftex.errors import DifftexError

from .geometry import (
    Intrinsics,
    Pose,
    look_at,
    material_corners_world,
    matrix_to_quaternion,
    project,
    rotation_about,
    rotvec_to_matrix,
)
from .scene import ImuSpec, TrajectorySpec

NORTH = np.array([0.0, 1.0, 0.0])


@dataclass
class PlannedFrame:
    pose: Pose
    time: float
    azimuth_deg: float
    elevation_deg: float
    distance_m: float


def reference_distance(intr: Intrinsics, size_m, fill: float) -> float:
    """Camera height at which the sample spans ``fill`` of the image (the tighter axis)."""
    w, h = size_m
    return max(intr.fx * w / (fill * intr.width), intr.fy * h / (fill * intr.height))


def in_view(intr: Intrinsics, pose: Pose, size_m, margin_px: float) -> bool:
    corners = np.concatenate([material_corners_world(size_m), np.zeros((4, 1))], axis=1)
    uv, depth = project(intr, pose, corners)
    lo = np.array([margin_px, margin_px])
    hi = np.array([intr.width - 1 - margin_px, intr.height - 1 - margin_px])
    return bool(np.all(depth > 0) and np.all(uv >= lo) and np.all(uv <= hi))


def _direction(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """Unit vector from the sample towards a camera at compass bearing / elevation."""
    ce = math.cos(elevation_rad)
    return np.array(
        [math.sin(azimuth_rad) * ce, math.cos(azimuth_rad) * ce, math.sin(elevation_rad)]
    )


def _posed(intr, size_m, margin, target, direction, distance, up_hint, roll) -> tuple[Pose, float]:
    for _ in range(200):
        pose = look_at(target + distance * direction, target, up_hint, roll)
        if in_view(intr, pose, size_m, margin):
            return pose, distance
        distance *= 1.05
    raise DifftexError(
        "cannot fit the sample into the image",
        "trajectory",
        fix="lower trajectory.reference_fill or trajectory.margin_px",
    )


def plan_trajectory(spec: TrajectorySpec, intr: Intrinsics, size_m, rng) -> list[PlannedFrame]:
    """Reference frame first, then ``spec.frames`` frames around the hemisphere."""
    d_ref = reference_distance(intr, size_m, spec.reference_fill)
    frames = []
    tilt = math.radians(spec.reference_tilt_deg) * rng.uniform(0.3, 1.0)
    tilt_az = rng.uniform(0, 2 * math.pi)
    roll = math.radians(spec.reference_roll_deg) * rng.uniform(-1, 1)
    # image-up towards north, tilted slightly: the photographer stands south of the table
    pose, dist = _posed(
        intr,
        size_m,
        spec.margin_px,
        np.zeros(3),
        _direction(tilt_az, math.pi / 2 - tilt),
        d_ref,
        NORTH,
        roll,
    )
    frames.append(PlannedFrame(pose, 0.0, math.degrees(tilt_az), 90 - math.degrees(tilt), dist))
    n = spec.frames
    if n == 0:
        return frames
    offset = rng.uniform(0, 2 * math.pi)
    strata = rng.permutation(n)
    t = 0.0
    lo, hi = (math.radians(v) for v in spec.elevation_deg)
    for k in range(n):
        az = offset + 2 * math.pi * (k + rng.uniform(0.15, 0.85)) / n
        el = lo + (hi - lo) * (strata[k] + rng.uniform(0, 1)) / n
        d = d_ref * rng.uniform(*spec.distance_scale)
        r = spec.aim_jitter_m * math.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * math.pi)
        target = np.array([r * math.cos(a), r * math.sin(a), 0.0])
        direction = _direction(az, el)
        horizontal = -direction * np.array([1.0, 1.0, 0.0])
        up_hint = horizontal if np.linalg.norm(horizontal) > 1e-3 else NORTH
        roll = math.radians(spec.roll_deg) * rng.uniform(-1, 1)
        pose, dist = _posed(intr, size_m, spec.margin_px, target, direction, d, up_hint, roll)
        t += spec.frame_interval_s * rng.uniform(0.8, 1.2)
        frames.append(PlannedFrame(pose, t, math.degrees(az) % 360, math.degrees(el), dist))
    return frames


@dataclass
class ImuModel:
    """What the phone's rotation vector reports: truth, then per-frame noise, gyro drift and a
    magnetometer heading bias, all as rotations on the world side:
    ``R_reported = Rz(yaw_bias) @ exp(drift_axis * rate * t) @ exp(noise) @ R_true``."""

    noise_rad: float
    yaw_bias_rad: float
    drift_axis: np.ndarray
    drift_rate_rad_s: float

    @classmethod
    def from_spec(cls, spec: ImuSpec, rng) -> ImuModel:
        axis = rng.normal(size=3)
        return cls(
            math.radians(spec.noise_deg),
            math.radians(spec.yaw_bias_deg),
            axis / np.linalg.norm(axis),
            math.radians(spec.drift_deg_per_min) / 60.0,
        )

    def reported(self, r_true: np.ndarray, time: float, rng) -> np.ndarray:
        noise = (
            rotvec_to_matrix(rng.normal(0.0, self.noise_rad, size=3))
            if self.noise_rad > 0
            else np.eye(3)
        )
        drift = rotation_about(self.drift_axis, self.drift_rate_rad_s * time)
        bias = rotation_about([0, 0, 1], self.yaw_bias_rad)
        return bias @ drift @ noise @ r_true

    def record(self) -> dict:
        return {
            "noise_deg": math.degrees(self.noise_rad),
            "yaw_bias_deg": math.degrees(self.yaw_bias_rad),
            "drift_axis": [float(v) for v in self.drift_axis],
            "drift_deg_per_s": math.degrees(self.drift_rate_rad_s),
            "model": "R_reported = Rz(yaw_bias) @ exp(drift_axis*rate*t) @ exp(noise) @ R_true",
        }


def imu_orientations(model: ImuModel, planned: list[PlannedFrame], rng) -> list[np.ndarray]:
    """Reported device->world quaternions [w, x, y, z], one per frame."""
    return [
        matrix_to_quaternion(model.reported(f.pose.device_rotation(), f.time, rng)) for f in planned
    ]
