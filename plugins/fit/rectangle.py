"""The rectangle model of the fitter: a rectangle on the sample's plane, its projection into the
reference image, its outline pixels and the moves the annealing proposes.

See :mod:`difftex.plugins.fit.stage` for the geometry and the objective.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from difftex.geometry import plane_homography, project_with_depth

#: smallest half size of a candidate, in plane units (about pixels)
MIN_HALF_SIZE = 0.5
#: standard deviation of a rotation move at amplitude 1, radians (the angle starts close: the
#: outline's dominant direction)
ROTATION_SCALE = 0.1
#: move kinds (see propose)
MOVE_COUNT = 5
#: below this elevation of the camera over the plane (z of the direction towards the camera)
#: the orientation is not trusted and the view is taken as fronto-parallel
MIN_CAMERA_ELEVATION = 0.1


# ---------------------------------------------------------------------------- geometry


def rectangle_corners(state) -> np.ndarray:
    """Plane corners (4, 2) of ``state = (cx, cy, a, b, theta)`` (centre, half sizes along the
    rotated axes u = (cos, sin), v = (-sin, cos)): c - au - bv, c + au - bv, c + au + bv,
    c - au + bv."""
    cx, cy, a, b, t = state
    u = np.array([math.cos(t), math.sin(t)])
    v = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    return np.array([c - a * u - b * v, c + a * u - b * v, c + a * u + b * v, c - a * u + b * v])


def quad_area(corners) -> float:
    """Absolute shoelace area of a (4, 2) polygon."""
    x, y = corners[:, 0], corners[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def signed_area(corners) -> float:
    """Shoelace area; positive for clockwise-on-screen order (y down): TL, TR, BR, BL."""
    x, y = corners[:, 0], corners[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def segment_cells(p, q) -> np.ndarray:
    """(N, 2) integer (ix, iy) of every pixel whose square the segment p-q passes through.

    Pixel (i, j) covers [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5). The segment is cut where it
    crosses pixel boundaries; the pixel holding each piece's midpoint, plus those of both ends,
    is in (the exact grid traversal of Amanatides and Woo, which the OpenCL kernel walks step
    by step). Consecutive pixels share a side, except where the segment passes exactly through
    a pixel corner, which no 4-connected path can cross either.
    """
    P = np.asarray(p, dtype=np.float64) + 0.5
    Q = np.asarray(q, dtype=np.float64) + 0.5
    d = Q - P
    ts = [np.array([0.0, 1.0])]
    for axis in (0, 1):
        if d[axis] != 0:
            lo, hi = sorted((P[axis], Q[axis]))
            ints = np.arange(math.floor(lo) + 1, math.ceil(hi), dtype=np.float64)
            ts.append((ints - P[axis]) / d[axis])
    t = np.sort(np.concatenate(ts))
    keep = np.diff(t) > 1e-12
    mids = 0.5 * (t[:-1] + t[1:])[keep]
    pts = np.concatenate([P[None], P + mids[:, None] * d, Q[None]])
    return np.floor(pts).astype(np.intp)


def outline_pixels(corners, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(ix, iy) of the pixels inside the image that the closed polygon's outline passes
    through (:func:`segment_cells` of each edge); pixels outside the image are left out (they
    count as material)."""
    cells = np.concatenate(
        [segment_cells(corners[i], corners[(i + 1) % len(corners)]) for i in range(len(corners))]
    )
    inside = (
        (cells[:, 0] >= 0) & (cells[:, 0] < width) & (cells[:, 1] >= 0) & (cells[:, 1] < height)
    )
    return cells[inside, 0], cells[inside, 1]


@dataclass
class RectangleProblem:
    """The mask and the plane homography: what a candidate rectangle is tested against.

    Shared by the numpy reference and the OpenCL fitter so both search the same space.
    """

    mask: np.ndarray  # bool H x W, True = material
    H: np.ndarray  # plane -> image
    H_inv: np.ndarray  # image -> plane

    @classmethod
    def create(cls, mask, K, R_cam_from_world=None) -> RectangleProblem:
        H = plane_homography(K, R_cam_from_world)
        return cls(np.ascontiguousarray(mask, dtype=bool), H, np.linalg.inv(H))

    @property
    def width(self) -> int:
        return self.mask.shape[1]

    @property
    def height(self) -> int:
        return self.mask.shape[0]

    def image_corners(self, state) -> tuple[np.ndarray, np.ndarray]:
        return project_with_depth(self.H, rectangle_corners(state))

    def to_plane(self, pixels) -> np.ndarray:
        return project_with_depth(self.H_inv, pixels)[0]

    def inside_image(self, corners, depth) -> bool:
        eps = 1e-9
        return bool(
            np.all(depth > 0)
            and np.all(corners[:, 0] >= -0.5 - eps)
            and np.all(corners[:, 0] <= self.width - 0.5 + eps)
            and np.all(corners[:, 1] >= -0.5 - eps)
            and np.all(corners[:, 1] <= self.height - 0.5 + eps)
        )

    def evaluate(self, state) -> float:
        """Projected area in pixels if ``state`` is feasible, else -1."""
        if state[2] < MIN_HALF_SIZE or state[3] < MIN_HALF_SIZE:
            return -1.0
        corners, depth = self.image_corners(state)
        if not self.inside_image(corners, depth):
            return -1.0
        ix, iy = outline_pixels(corners, self.width, self.height)
        if not self.mask[iy, ix].all():
            return -1.0
        return quad_area(corners)


def move_edge(state, edge: int, delta: float) -> np.ndarray:
    """``state`` with one edge pushed outwards by ``delta`` plane units (inwards if negative):
    edge 0 = +u side, 1 = -u, 2 = +v, 3 = -v; the opposite edge stays put."""
    cx, cy, a, b, t = state
    u = (math.cos(t), math.sin(t))
    v = (-u[1], u[0])
    axis, sign = (
        (u, 1.0) if edge == 0 else (u, -1.0) if edge == 1 else (v, 1.0) if edge == 2 else (v, -1.0)
    )
    half = 0.5 * delta
    out = np.array([cx + sign * half * axis[0], cy + sign * half * axis[1], a, b, t])
    out[2 if edge < 2 else 3] += half
    return out


def rotate_inside(state, delta: float) -> np.ndarray:
    """``state`` turned by ``delta`` radians about its centre and shrunk just enough to stay
    inside the unturned rectangle, so that a turn of a feasible rectangle stays feasible (a
    plain turn of a rectangle that touches the boundary almost never does)."""
    out = np.array(state, dtype=np.float64)
    a, b = out[2], out[3]
    c, s = math.cos(delta), abs(math.sin(delta))
    k = min(a / (a * c + b * s), b / (a * s + b * c))
    out[2] *= k
    out[3] *= k
    out[4] += delta
    return out


def propose(state, move: int, step: float) -> np.ndarray:
    """Move 0-3: push an edge by ``step * (a + b)`` (:func:`move_edge`); move 4: turn by
    ``step * ROTATION_SCALE`` inside the current rectangle (:func:`rotate_inside`)."""
    if move < 4:
        return move_edge(state, move, step * (state[2] + state[3]))
    return rotate_inside(state, step * ROTATION_SCALE)
