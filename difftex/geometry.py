"""Shared geometry of frames, cameras and homographies, for the stage plugins and the importer.

Several stages need the same small pieces of projective geometry: the selector turns orientations
into viewing directions, the matcher checks that an estimated homography is plausible, the scorer
and the compositor warp frames onto the reference, the fitter and the ECC refinement map the
material's plane into a frame, the importer interpolates and re-expresses orientations. They live
here once, as plain numpy/OpenCV functions, so every user agrees on the conventions:

- pixel coordinates follow OpenCV (centre of the top-left pixel is (0, 0), x right, y down);
- homographies are float64 3 x 3 and map frame pixels to reference pixels;
- quaternions are ``[w, x, y, z]``, device -> world (Android's rotation vector; world z up).

The framework never imports this module at start-up (``difftex --version`` stays fast); the
simulator keeps its own geometry on purpose, so that its ground truth does not share code with
what it checks.

Public API (kept stable; stages and the importer import it):

quaternions: ``normalize``, ``multiply``, ``conjugate``, ``about_axis``, ``angle_between``,
``canonical``, ``make_continuous``, ``slerp``, ``from_matrix`` (the importer calls them as
``quat.<name>``), ``quaternion_to_rotation(q)``;
cameras: ``camera_direction(q)``, ``camera_from_world(q)``, ``angle_deg(u, v)``;
plane homographies and projections: ``plane_homography(K, R)``, ``project_with_depth(H, points)``,
``image_corners(width, height)``, ``project_points(H, points)``,
``corner_distances(H_a, H_b, width, height)``, ``homography_corner_error(H_a, H_b, width, height)``,
``resize_transform(src_size, dst_size)``, ``scale_homography(H, frame_to_work, ref_to_work)``,
``homography_defect(H, width, height, points=None, max_scale=8.0)``,
``warp_to_reference(image, H, size)``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: the direction, in device axes, from the screen towards the user: the back camera looks along -z,
#: so this is the direction from the photographed surface back to the camera
DEVICE_BACK = np.array([0.0, 0.0, 1.0])
#: device axes -> OpenCV camera axes (x same; y and z flipped: the back camera looks along -z)
DEVICE_TO_CV = np.diag([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------- quaternions


def normalize(q) -> np.ndarray:
    """``q`` (or each row of an N x 4 array) scaled to unit length."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conjugate(q) -> np.ndarray:
    """The inverse rotation of the unit quaternion ``q``."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def about_axis(axis, angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about ``axis`` (right-handed)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle_rad / 2)], math.sin(angle_rad / 2) * axis])


def angle_between(a, b) -> float:
    """Rotation angle in radians taking ``a`` to ``b`` (``q`` and ``-q`` are the same rotation)."""
    d = abs(float(np.dot(normalize(a), normalize(b))))
    return 2.0 * math.acos(min(1.0, d))


def canonical(q) -> np.ndarray:
    """``q`` or ``-q``, whichever has ``w >= 0`` (one spelling per rotation in files)."""
    q = normalize(q)
    return -q if q[0] < 0 else q


def make_continuous(qs: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive samples lie in one hemisphere (slerp takes the short way)."""
    out = np.array(qs, dtype=np.float64, copy=True)
    for i in range(1, len(out)):
        if np.dot(out[i - 1], out[i]) < 0:
            out[i] = -out[i]
    return out


def slerp(a, b, t: float) -> np.ndarray:
    """Spherical linear interpolation from ``a`` (t=0) to ``b`` (t=1), the short way round."""
    a = normalize(a)
    b = normalize(b)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:  # nearly equal: linear interpolation is exact enough and stable
        return normalize(a + t * (b - a))
    theta = math.acos(d)
    s = math.sin(theta)
    return (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / s


def from_matrix(m) -> np.ndarray:
    """Unit quaternion of rotation matrix ``m`` (Shepperd's method, stable for any angle)."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return canonical(q)


def quaternion_to_rotation(q) -> np.ndarray:
    """3 x 3 rotation matrix of the unit quaternion ``q = [w, x, y, z]`` (normalised here).

    Applied to device-axis vectors it gives world-axis vectors (device -> world).
    """
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_direction(q) -> np.ndarray:
    """Unit world vector from the surface towards the camera: ``R(q) @ [0, 0, 1]``.

    The back camera looks along device -z, so the opposite of its viewing direction is device +z.
    A phone held flat above a table, screen up, gives ``[0, 0, 1]`` (the zenith).
    """
    return quaternion_to_rotation(q) @ DEVICE_BACK


# ---------------------------------------------------------------------------- cameras


def camera_from_world(q) -> np.ndarray:
    """Rotation world -> OpenCV camera for the device -> world quaternion ``q = [w, x, y, z]``."""
    return DEVICE_TO_CV @ quaternion_to_rotation(q).T


def angle_deg(u, v) -> float:
    """Angle between two vectors in degrees (robust near 0 and 180 degrees)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v))))


# ---------------------------------------------------------------------------- plane homographies


def plane_homography(K, R_cam_from_world=None) -> np.ndarray:
    """Homography plane (X, Y) -> image pixels, the camera ``K[0, 0]`` units above the origin.

    ``R_cam_from_world=None`` is the fronto-parallel view (camera looking straight down, image
    x along world X, image y along world -Y). The third homogeneous coordinate of ``H @ (X, Y, 1)``
    is the point's depth in front of the camera (positive when visible).
    """
    K = np.asarray(K, dtype=np.float64)
    R = DEVICE_TO_CV if R_cam_from_world is None else np.asarray(R_cam_from_world, np.float64)
    height = K[0, 0]
    return K @ np.column_stack([R[:, 0], R[:, 1], -height * R[:, 2]])


def project_with_depth(H, points) -> tuple[np.ndarray, np.ndarray]:
    """``H`` applied to (N, 2) points: (pixels (N, 2), depth w (N,)).

    Notes
    -----
    Computed as ``points @ H[:, :2].T + H[:, 2]``, which can differ from :func:`project_points`
    in the last bit; the fitter's results are defined by this form.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hom = pts @ H[:, :2].T + H[:, 2]
    w = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return hom[:, :2] / w[:, None], w


# ---------------------------------------------------------------------------- projections


def image_corners(width: int, height: int) -> np.ndarray:
    """The four outer pixel centres of a ``width`` x ``height`` image, clockwise from top-left,
    as a (4, 2) float64 array: (0, 0), (W-1, 0), (W-1, H-1), (0, H-1)."""
    return np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64
    )


def project_points(H, points) -> np.ndarray:
    """Apply homography ``H`` to (N, 2) points; returns (N, 2) float64 (inf where w == 0)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hom = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(H, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return hom[:, :2] / hom[:, 2:3]


def corner_distances(H_a, H_b, width: int, height: int) -> np.ndarray:
    """Distances (4,) between where ``H_a`` and ``H_b`` send the corners of a ``width`` x
    ``height`` image: the usual way to say how far apart two homographies are, in pixels of
    their common target."""
    corners = image_corners(width, height)
    return np.linalg.norm(project_points(H_a, corners) - project_points(H_b, corners), axis=1)


def homography_corner_error(H_a, H_b, width: int, height: int) -> float:
    """The largest of :func:`corner_distances` (pixels)."""
    return float(np.max(corner_distances(H_a, H_b, width, height)))


def resize_transform(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """3 x 3 map from pixel coordinates of an image of ``src_size = (width, height)`` to those of
    the same image resized by ``cv2.resize`` to ``dst_size``.

    ``cv2.resize`` aligns pixel *areas*, so with OpenCV's pixel-centre coordinates a point x goes
    to ``(x + 0.5) * s - 0.5`` (``s = dst / src`` per axis), not to ``x * s``.
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def scale_homography(H_work, frame_to_work, ref_to_work) -> np.ndarray:
    """A homography estimated between resized images, expressed at full resolution:
    ``inv(ref_to_work) @ H_work @ frame_to_work`` (normalised so ``H[2, 2] = 1``)."""
    H = np.linalg.inv(ref_to_work) @ np.asarray(H_work, dtype=np.float64) @ frame_to_work
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def homography_defect(
    H, width: int, height: int, points=None, max_scale: float = 8.0
) -> str | None:
    """Why homography ``H`` (frame -> reference) cannot be a view of a plane, or None if it can.

    A homography fitted to a few bad matches may be finite and still absurd. Where two cameras
    both see a plane, the map between their images keeps one side of the plane's horizon
    (``w = H[2] . (x, y, 1)`` of one sign), never mirrors (local Jacobian determinant
    ``det(H) / w**3`` positive once ``w > 0``) and changes areas by a bounded factor. This is
    checked at ``points`` ((N, 2) frame pixels: the matcher passes its inliers, the part of the
    frame known to show the plane) or, if None, at the frame's four corners: a steep frame may
    legitimately see above the plane's horizon, so its corners are not always fair to test.

    Checked, in order: non-finite entries, near-singular matrix, points on both sides of the
    horizon, flipped orientation (negative determinant: a mirror image, so the projected frame
    is not a consistently oriented convex quad), and a local area scale outside
    ``[1/max_scale**2, max_scale**2]``.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        return "non-finite homography"
    scale = np.abs(H).max()
    if scale == 0:
        return "zero homography"
    Hn = H / scale
    singular = np.linalg.svd(Hn, compute_uv=False)
    if singular[-1] < 1e-9 * singular[0]:
        return "near-singular homography"
    pts = (
        image_corners(width, height)
        if points is None
        else np.asarray(points, dtype=np.float64).reshape(-1, 2)
    )
    if len(pts) == 0:
        return None
    w = np.column_stack([pts, np.ones(len(pts))]) @ Hn[2]
    if not (np.all(w > 0) or np.all(w < 0)):
        return (
            "horizon crosses the frame (corners map behind the camera)"
            if points is None
            else "support points lie on both sides of the horizon"
        )
    if w[0] < 0:
        Hn, w = -Hn, -w
    det = float(np.linalg.det(Hn))
    if det <= 0:
        return "flips orientation (mirror-image mapping)"
    area = det / w**3
    lo, hi = float(area.min()), float(area.max())
    if lo < 1.0 / max_scale**2 or hi > max_scale**2:
        bad = lo if lo < 1.0 / max_scale**2 else hi
        return f"absurd scale (local area x {bad:.3g})"
    return None


def warp_to_reference(image: np.ndarray, H, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Warp a frame onto the reference: ``(warped, valid)``.

    ``size = (width, height)`` of the reference; ``H`` maps frame pixels to reference pixels.
    Bilinear (``INTER_LINEAR``), zero outside the frame (``BORDER_CONSTANT``). ``valid`` is a bool
    H x W mask of the reference pixels whose bilinear footprint lies entirely inside the frame
    (a warped all-ones image equals 1 there): pixels half-blended with the black border would
    otherwise read as dark data and win a per-pixel minimum.
    """
    H = np.asarray(H, dtype=np.float64)
    width, height = int(size[0]), int(size[1])
    warped = cv2.warpPerspective(
        image,
        H,
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    ones = np.ones(image.shape[:2], dtype=np.float32)
    coverage = cv2.warpPerspective(
        ones,
        H,
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    valid = coverage >= 1.0 - 1e-4
    return warped, valid
