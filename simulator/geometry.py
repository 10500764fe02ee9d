"""Cameras, poses, quaternions and plane homographies of the simulated rig.

Conventions (docs/DESIGN.md section 2): world x east, y north, z up; the material lies in the plane
z = 0 centred on the origin, its texture's top edge towards north. Camera matrices here use the
OpenCV camera frame (x right, y down, z forward, pixel centre of the top-left pixel at (0, 0)); the
phone's device frame is x right, y up along the screen, z out of the screen, so the back camera
looks along device -z and ``R_device = R_camera @ diag(1, -1, -1)``.

The simulator keeps this geometry of its own on purpose, rather than importing
:mod:`difftex.geometry` (the plugins' and importer's): the ground truth it writes stays
independent of the code it is used to check, so a convention error in one shows up as a test
failure instead of agreeing with itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from difftex.capture import Camera

#: OpenCV camera axes -> device axes (x same, y and z flipped)
CAMERA_TO_DEVICE = np.diag([1.0, -1.0, -1.0])


class Intrinsics(Camera):
    """The framework's pinhole camera (OpenCV conventions), with the simulator's helpers."""

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        return cls.default(width, height, hfov_deg)

    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.width / 2) / self.fx))


@dataclass(frozen=True)
class Pose:
    """Camera pose: ``rotation`` (3x3, OpenCV camera axes -> world) and ``centre`` (metres)."""

    rotation: np.ndarray
    centre: np.ndarray

    def camera_to_world(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.centre
        return m

    def device_rotation(self) -> np.ndarray:
        return self.rotation @ CAMERA_TO_DEVICE

    def world_to_camera(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.rotation.T
        return r, -r @ self.centre


def normalize(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix (right-handed, counter-clockwise looking down ``axis``)."""
    k = normalize(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * kx + (1 - math.cos(angle_rad)) * (kx @ kx)


def rotvec_to_matrix(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    return np.eye(3) if angle < 1e-15 else rotation_about(v / angle, angle)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Axis * angle of a rotation matrix (angle in [0, pi])."""
    q = matrix_to_quaternion(r)
    w, xyz = q[0], q[1:]
    s = float(np.linalg.norm(xyz))
    if s < 1e-15:
        return np.zeros(3)
    return xyz / s * 2 * math.atan2(s, w)


def look_at(centre, target, up_hint, roll_rad: float = 0.0) -> Pose:
    """Pose of a camera at ``centre`` looking at ``target`` with image-up towards ``up_hint``,
    then rolled by ``roll_rad`` about the viewing axis."""
    z = normalize(np.asarray(target, float) - np.asarray(centre, float))
    up = np.asarray(up_hint, dtype=np.float64)
    up = up - np.dot(up, z) * z
    if np.linalg.norm(up) < 1e-9:
        raise ValueError("up_hint is parallel to the viewing direction")
    y = -normalize(up)
    x = np.cross(y, z)
    rot = np.stack([x, y, z], axis=1)
    if roll_rad:
        rot = rotation_about(z, roll_rad) @ rot
    return Pose(rot, np.asarray(centre, dtype=np.float64))


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix."""
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_matrix(q) -> np.ndarray:
    w, x, y, z = normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def plane_homography(intr: Intrinsics, pose: Pose, z: float = 0.0) -> np.ndarray:
    """Homography from world plane coordinates (X, Y) at height ``z`` to frame pixels."""
    r, t = pose.world_to_camera()
    m = np.stack([r[:, 0], r[:, 1], t + z * r[:, 2]], axis=1)
    return intr.matrix() @ m


def texture_to_plane(size_m, texture_px) -> np.ndarray:
    """Texture pixel coordinates (OpenCV, texel centres at integers) -> plane metres.

    Texel (0, 0)'s outer corner is the material's north-west corner; texture x runs east,
    texture y south.
    """
    w, h = size_m
    tw, th = texture_px
    return np.array(
        [
            [w / tw, 0.0, -w / 2 + 0.5 * w / tw],
            [0.0, -h / th, h / 2 - 0.5 * h / th],
            [0.0, 0.0, 1.0],
        ]
    )


def material_corners_world(size_m) -> np.ndarray:
    """Corners of the material in the order of texture corners (0,0), (W,0), (W,H), (0,H)."""
    w, h = size_m
    return np.array([[-w / 2, h / 2], [w / 2, h / 2], [w / 2, -h / 2], [-w / 2, -h / 2]])


def apply_homography(h: np.ndarray, pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    p = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ h.T
    return p[:, :2] / p[:, 2:3]


def project(intr: Intrinsics, pose: Pose, points_world) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates and camera-space depth of world points."""
    r, t = pose.world_to_camera()
    pc = np.asarray(points_world, dtype=np.float64) @ r.T + t
    uv = pc @ intr.matrix().T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def pixel_rays(intr: Intrinsics, pose: Pose, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """World-space (unnormalised) ray directions through pixel coordinates ``xs``, ``ys``
    (computed in their float precision)."""
    dtype = np.result_type(xs, ys)
    dx = (xs - dtype.type(intr.cx)) / dtype.type(intr.fx)
    dy = (ys - dtype.type(intr.cy)) / dtype.type(intr.fy)
    r = pose.rotation.astype(dtype)
    return r[:, 0] * dx[..., None] + r[:, 1] * dy[..., None] + r[:, 2]
