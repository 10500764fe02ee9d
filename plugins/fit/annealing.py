"""Fitting the sample's rectangle (``fitter.annealing``): simulated annealing of a projected
rectangle inside the segmentation mask, then a sub-pixel refinement of its edges.

Why a *projected* rectangle: the sample is a flat rectangle seen in perspective, so its outline in
the reference image is the image of a rectangle on the sample's plane under the plane-to-image
homography. That homography is known up to the camera's position from the reference frame's IMU
orientation and the camera intrinsics, and the position is what the rectangle's own position and
size parametrise. The search therefore has five parameters (centre, half sizes, in-plane angle),
not eight, and every candidate is a plausible view of a rectangle.

Geometry (:func:`plane_homography`): world z is the plane's normal; the camera is placed
``fx`` units above the world origin (so that one plane unit is about one pixel near the principal
point of a fronto-parallel view); a plane point ``(X, Y)`` maps to ``K @ R_cw @ ((X, Y, 0) - C)``.
``R_cw`` (world -> OpenCV camera) is ``diag(1, -1, -1) @ R(q).T`` for the device -> world
quaternion ``q`` (Android axes: device x right, y up, z out of the screen; the back camera looks
along device -z). Without an orientation the view is taken as fronto-parallel (``q`` = identity:
phone flat, camera looking straight down).

Objective and constraint: maximise the projected area in pixels with no background pixel (mask
False) inside. The segmenter floods the background from the image border, so every background
pixel is connected to the border; a candidate inside the image then contains a background pixel
only if one lies on its outline. The test is therefore the outline alone (:func:`outline_pixels`):
every pixel whose square an edge passes through (an exact grid traversal, 4-connected, so that no
background path can slip through between two outline pixels). Pixels outside the image count as
material (a
sample cut by the border ends at the image edge), but every corner must lie inside the image,
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, and in front of the camera.

Corner convention (DESIGN.md): corners are reference-image points (OpenCV: the centre of the
top-left pixel is (0, 0)) of the texture's corners (0, 0), (W, 0), (W, H), (0, H), i.e. of the
material's *edges*, clockwise on screen, corner 0 the one that makes texture "up" point up in the
image (:func:`order_corners`). ``Quad.aspect`` is the metric width / height on the plane.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Image, Mask, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param
from difftex.stage import Stage

from ..composite.exposure import tone_curve_for
from difftex.geometry import (camera_direction, camera_from_world, plane_homography,
                              project_with_depth, resize_transform)
from difftex.imaging import as_grey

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
    cells = np.concatenate([segment_cells(corners[i], corners[(i + 1) % len(corners)])
                            for i in range(len(corners))])
    inside = ((cells[:, 0] >= 0) & (cells[:, 0] < width) & (cells[:, 1] >= 0)
              & (cells[:, 1] < height))
    return cells[inside, 0], cells[inside, 1]


@dataclass
class RectangleProblem:
    """The mask and the plane homography: what a candidate rectangle is tested against.

    Shared by the numpy reference and the OpenCL fitter so both search the same space.
    """

    mask: np.ndarray           # bool H x W, True = material
    H: np.ndarray              # plane -> image
    H_inv: np.ndarray          # image -> plane

    @classmethod
    def create(cls, mask, K, R_cam_from_world=None) -> "RectangleProblem":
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
        return bool(np.all(depth > 0)
                    and np.all(corners[:, 0] >= -0.5 - eps)
                    and np.all(corners[:, 0] <= self.width - 0.5 + eps)
                    and np.all(corners[:, 1] >= -0.5 - eps)
                    and np.all(corners[:, 1] <= self.height - 0.5 + eps))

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
    axis, sign = (u, 1.0) if edge == 0 else (u, -1.0) if edge == 1 else \
        (v, 1.0) if edge == 2 else (v, -1.0)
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


# ---------------------------------------------------------------------------- initialisation

def _as_uint8(mask) -> np.ndarray:
    """A bool mask as 0/1 uint8 for OpenCV (a view, no copy, of a contiguous bool array)."""
    return np.ascontiguousarray(mask, dtype=bool).view(np.uint8)


def _contour_on_plane(problem: RectangleProblem) -> tuple[np.ndarray, np.ndarray]:
    """The mask's largest outer contour as a polygon on the plane: (vertices (N, 2), on_border
    (N,)), the pixel contour simplified first (Douglas-Peucker, 1.5 px) so that its sides are
    long, straight chords; ``on_border`` marks vertices on the image's outermost pixels (a cut
    by the border, not an edge of the sample)."""
    contours, _ = cv2.findContours(_as_uint8(problem.mask), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    contour = max(contours, key=cv2.contourArea)
    pix = cv2.approxPolyDP(contour, 1.5, True).reshape(-1, 2).astype(np.float64)
    on_border = ((pix[:, 0] <= 0) | (pix[:, 1] <= 0) | (pix[:, 0] >= problem.width - 1)
                 | (pix[:, 1] >= problem.height - 1))
    plane = problem.to_plane(pix)
    good = np.all(np.isfinite(plane), axis=1)
    return plane[good], on_border[good]


def dominant_angles(plane_polygon, on_border, count: int = 2) -> list[float]:
    """The in-plane directions (radians, in [-pi/4, pi/4)) along which most of the outline's
    length runs, modulo 90 degrees: a rectangle's sides are its two perpendicular directions.

    The polygon's sides (except those along the image border) vote their length into 1-degree
    bins, smoothed over +-2 degrees; the ``count`` highest peaks at least 8 degrees apart,
    each refined by a length-weighted circular mean of the sides near it, best first.
    """
    pts = np.asarray(plane_polygon, dtype=np.float64)
    if len(pts) < 3:
        return [0.0]
    sides = np.roll(pts, -1, axis=0) - pts
    keep = ~(on_border & np.roll(on_border, -1))
    sides = sides[keep]
    if len(sides) == 0:
        return [0.0]
    length = np.hypot(sides[:, 0], sides[:, 1])
    angle4 = 4.0 * np.arctan2(sides[:, 1], sides[:, 0])    # period 90 deg -> 360 deg
    bins = np.floor(((angle4 % (2 * np.pi)) / (2 * np.pi)) * 90).astype(int) % 90
    hist = np.bincount(bins, weights=length, minlength=90)
    smooth = sum(np.roll(hist, k) for k in range(-2, 3))
    peaks: list[int] = []
    for b in np.argsort(-smooth, kind="stable"):
        if smooth[b] <= 0:
            break
        if all(min(abs(b - p), 90 - abs(b - p)) > 8 for p in peaks):
            peaks.append(int(b))
        if len(peaks) == count:
            break
    out = []
    for b in peaks:
        near = np.minimum(np.abs(bins - b), 90 - np.abs(bins - b)) <= 3
        z = np.sum(length[near] * np.exp(1j * angle4[near]))
        theta = float(np.angle(z)) / 4.0
        out.append((theta + math.pi / 4) % (math.pi / 2) - math.pi / 4)
    return out or [0.0]


def _shrink_to_fit(problem: RectangleProblem, state, bisections: int = 16):
    """``state`` scaled about its centre by the largest feasible factor in (0, 1], or None."""
    state = np.asarray(state, dtype=np.float64)
    if problem.evaluate(state) > 0:
        return state
    lo, hi = 0.0, 1.0
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        trial = state.copy()
        trial[2:4] *= mid
        if problem.evaluate(trial) > 0:
            lo = mid
        else:
            hi = mid
    if lo <= 0:
        return None
    state = state.copy()
    state[2:4] *= lo
    return state


def _bounding_state(plane_contour, theta: float) -> np.ndarray:
    """The rectangle at angle ``theta`` bounding the contour on the plane."""
    u = np.array([math.cos(theta), math.sin(theta)])
    v = np.array([-u[1], u[0]])
    pu, pv = plane_contour @ u, plane_contour @ v
    cu, cv_ = 0.5 * (pu.min() + pu.max()), 0.5 * (pv.min() + pv.max())
    centre = cu * u + cv_ * v
    return np.array([centre[0], centre[1], 0.5 * (pu.max() - pu.min()),
                     0.5 * (pv.max() - pv.min()), theta])


def _square_at(problem: RectangleProblem, pixel, radius: float, theta: float):
    """A small square on the plane centred under ``pixel``, about ``radius`` px in size (before
    :func:`_shrink_to_fit`), or None where the pixel does not map onto the plane."""
    centre = problem.to_plane(np.asarray(pixel, np.float64)[None])[0]
    if not np.all(np.isfinite(centre)):
        return None
    offsets = np.array([[radius, 0], [-radius, 0], [0, radius], [0, -radius]], np.float64)
    ring = problem.to_plane(np.asarray(pixel, np.float64) + offsets)
    half = 0.7 * float(np.min(np.linalg.norm(ring - centre, axis=1)))
    return np.array([centre[0], centre[1], half, half, theta])


def _kth_true(selected: np.ndarray, row_ends: np.ndarray, k: int) -> tuple[int, int]:
    """(row, column) of the ``k``-th True of a 2-D bool array in row-major order (what
    ``np.nonzero(selected)[.][k]`` gives, without building the index arrays of a 12-Mpx mask);
    ``row_ends``: the cumulative count of Trues at the end of each row."""
    row = int(np.searchsorted(row_ends, k, side="right"))
    before = int(row_ends[row - 1]) if row > 0 else 0
    return row, int(np.flatnonzero(selected[row])[k - before])


def material_distance(mask: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """``cv2.distanceTransform(mask, DIST_L2, 5)`` of the material's bounding box and a ring
    of one background pixel round it (clipped to the image), and the box's (x0, y0).

    Outside the box the distance is 0, and inside it equals the whole image's: every chamfer
    path to a background pixel beyond the ring is longer than one to the ring. A sample
    covering a third of a 12-Mpx image costs a third of the time.
    """
    mask8 = _as_uint8(mask)
    x, y, w, h = cv2.boundingRect(mask8)
    if w == 0 or h == 0:
        return np.zeros((0, 0), np.float32), (0, 0)
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    x1, y1 = min(x + w + 1, mask8.shape[1]), min(y + h + 1, mask8.shape[0])
    return cv2.distanceTransform(mask8[y0:y1, x0:x1], cv2.DIST_L2, 5), (x0, y0)


@dataclass
class StartCandidates:
    """The restarts' starting rectangles before they are made feasible: ``states[r]`` (plane
    state or None) is scaled about its centre until it fits (:func:`_shrink_to_fit`); those in
    ``push`` then have their edges pushed out once (:func:`push_edges`, 1 pass, 8 bisections).
    """

    states: list
    push: frozenset


def start_candidates(problem: RectangleProblem, restarts: int,
                     rng: np.random.Generator) -> StartCandidates:
    """The unshrunk starts of :func:`initial_states` (all its random draws, in its order)."""
    dist, (ox, oy) = material_distance(problem.mask)
    peak = float(dist.max()) if dist.size else 0.0
    if peak <= 0:
        return StartCandidates([None] * restarts, frozenset())
    contour, on_border = _contour_on_plane(problem)
    angles = dominant_angles(contour, on_border)
    theta0 = angles[0]
    best = np.unravel_index(int(np.argmax(dist)), dist.shape)
    best = (best[0] + oy, best[1] + ox)
    deep = dist >= 0.5 * peak
    deep_rows = np.cumsum(np.count_nonzero(deep, axis=1))
    states, push = [], set()
    for r in range(restarts):
        if r == 0 and len(contour) >= 3:
            states.append(_bounding_state(contour, theta0))
            push.add(0)
            continue
        if r <= 1:
            pixel, radius, theta = (best[1], best[0]), peak, theta0
        else:
            y, x = _kth_true(deep, deep_rows, int(rng.integers(int(deep_rows[-1]))))
            pixel = (x + ox, y + oy)
            radius = float(dist[y, x])
            if r % 2 == 0:
                theta = theta0 + rng.normal(0.0, math.radians(2.0))
            elif len(angles) > 1:
                theta = angles[1]
            else:
                theta = rng.uniform(-math.pi / 4, math.pi / 4)
        states.append(_square_at(problem, pixel, radius, theta))
    return StartCandidates(states, frozenset(push))


def initial_states(problem: RectangleProblem, restarts: int, rng: np.random.Generator):
    """One feasible starting rectangle per restart: a list of plane states (or None where a
    restart finds no feasible start).

    The angle comes from the mask's outline on the plane (:func:`dominant_angles`: with the IMU
    orientation the sides of a rectangular sample are perpendicular there). Restart 0 is the
    rectangle bounding the outline at the dominant angle, shrunk about its centre until it fits
    and its edges pushed out again (for a clean mask that is already close to the answer);
    restart 1 a small square in the mask's largest inscribed circle (the distance transform's
    maximum), same angle; the others small squares at random deep interior pixels (distance at
    least half the maximum), even ones at the dominant angle jittered by 2 degrees, odd ones at
    the second dominant angle (or a random one when there is none), each shrunk until its
    outline is all material. Annealing then takes each from there. Draws from ``rng`` in a
    fixed order (:func:`start_candidates`; the OpenCL fitter makes the same candidates feasible
    on its device).
    """
    candidates = start_candidates(problem, restarts, rng)
    states = []
    for r, state in enumerate(candidates.states):
        start = None if state is None else _shrink_to_fit(problem, state)
        if start is not None and r in candidates.push:
            start = push_edges(problem, start, passes=1, bisections=8)
        states.append(start)
    return states


# ---------------------------------------------------------------------------- annealing

@dataclass(frozen=True)
class Schedule:
    """Amplitude (relative step size) and temperature (relative area loss accepted with
    probability 1/e), both decreasing geometrically from start to end over a chain."""

    iterations: int = 200
    amplitude_start: float = 0.25
    amplitude_end: float = 0.002
    temperature_start: float = 0.01
    temperature_end: float = 1e-4

    def at(self, it: int) -> tuple[float, float]:
        frac = it / max(self.iterations - 1, 1)
        amp = self.amplitude_start * (self.amplitude_end / self.amplitude_start) ** frac
        temp = self.temperature_start * (self.temperature_end / self.temperature_start) ** frac
        return amp, temp


def anneal_chain(problem: RectangleProblem, state, schedule: Schedule,
                 rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """One Metropolis chain from a feasible ``state``: (best state, best area, acceptance rate).

    Each step picks a move uniformly (four edge pushes, one rotation) with a normal step scaled
    by the amplitude; infeasible candidates are rejected; a smaller area is accepted with
    probability ``exp((new - old) / (temperature * old))``.
    """
    state = np.asarray(state, dtype=np.float64)
    area = problem.evaluate(state)
    best, best_area, accepted = state, area, 0
    for it in range(schedule.iterations):
        amp, temp = schedule.at(it)
        move = int(rng.integers(MOVE_COUNT))
        candidate = propose(state, move, amp * float(rng.standard_normal()))
        new_area = problem.evaluate(candidate)
        if new_area <= 0:
            continue
        if new_area >= area or rng.random() < math.exp((new_area - area) / (temp * area)):
            state, area, accepted = candidate, new_area, accepted + 1
            if area > best_area:
                best, best_area = state, area
    return best, best_area, accepted / max(schedule.iterations, 1)


def push_edges(problem: RectangleProblem, state, passes: int = 2,
               bisections: int = 14) -> np.ndarray:
    """Push each edge outwards as far as it stays feasible (doubling, then bisection),
    ``passes`` times round."""
    state = np.asarray(state, dtype=np.float64)
    for _ in range(passes):
        for edge in range(4):
            lo, hi = 0.0, 0.01 * (state[2] + state[3])
            for _ in range(30):
                if problem.evaluate(move_edge(state, edge, hi)) <= 0:
                    break
                lo, hi = hi, 2.0 * hi
            else:
                hi = lo
            for _ in range(bisections):
                mid = 0.5 * (lo + hi)
                if problem.evaluate(move_edge(state, edge, mid)) > 0:
                    lo = mid
                else:
                    hi = mid
            state = move_edge(state, edge, lo)
    return state


#: turns (degrees) that :func:`polish_state` tries, coarse to fine
POLISH_TURNS_DEG = (0.4, 0.2, 0.1, 0.05)


def polish_state(problem: RectangleProblem, state) -> np.ndarray:
    """Close the last fraction of a pixel deterministically: :func:`push_edges`, then turns of
    +-0.4 ... 0.05 degrees (each followed by pushing the edges out again) kept while they gain
    area. Annealing ends within a step of the constraint, and a rectangle a fraction of a degree
    off cannot turn at all without first shrinking, which a cold chain no longer accepts."""
    state = push_edges(problem, state)
    area = problem.evaluate(state)
    for degrees in POLISH_TURNS_DEG:
        for _ in range(3):
            improved = False
            for sign in (1.0, -1.0):
                candidate = push_edges(problem, rotate_inside(state, sign * math.radians(degrees)),
                                       bisections=10)
                candidate_area = problem.evaluate(candidate)
                if candidate_area > area * (1 + 1e-7):
                    state, area, improved = candidate, candidate_area, True
                    break
            if not improved:
                break
    return state


# ---------------------------------------------------------------------------- corner order

def order_corners(corners, H_inv) -> tuple[np.ndarray, float]:
    """Corners in the texture's order and the metric aspect (width / height on the plane).

    Clockwise on screen (a counter-clockwise quad would mirror the texture), then the cyclic
    shift whose "up" edges (corner 3 -> 0 and 2 -> 1) point most nearly up in the image; ties
    (a quad at 45 degrees) go to the corner nearest the image's top-left.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    if signed_area(c) < 0:
        c = c[[0, 3, 2, 1]]
    best, best_score = c, -np.inf
    for k in range(4):
        s = np.roll(c, -k, axis=0)
        up = -((s[0, 1] - s[3, 1]) + (s[1, 1] - s[2, 1]))
        norm = np.linalg.norm(s[0] - s[3]) + np.linalg.norm(s[1] - s[2]) + 1e-12
        score = up / norm - 1e-6 * (s[0, 0] + s[0, 1]) / (1.0 + np.abs(c).max())
        if score > best_score:
            best, best_score = s, score
    plane = project_with_depth(H_inv, best)[0]
    width = 0.5 * (np.linalg.norm(plane[1] - plane[0]) + np.linalg.norm(plane[2] - plane[3]))
    height = 0.5 * (np.linalg.norm(plane[3] - plane[0]) + np.linalg.norm(plane[2] - plane[1]))
    return best, float(width / height)


# ---------------------------------------------------------------------------- reference

def anneal_rectangle(mask, K, R_cam_from_world=None, restarts: int = 7, iterations: int = 200,
                     rng=None, schedule: Schedule | None = None, polish: bool = True):
    """The largest projected rectangle inside ``mask``: ``(corners, area, info)``.

    - ``mask``: bool H x W, True = material; the background must be connected to the border
      (as the flood-fill segmenter makes it), since only candidate outlines are tested.
    - ``K``: 3 x 3 intrinsics in the mask's pixels; ``R_cam_from_world``: world -> OpenCV camera
      rotation (:func:`camera_from_world`), None = fronto-parallel.
    - ``restarts`` chains of ``iterations`` steps (:func:`anneal_chain`, :class:`Schedule`,
      whose ``iterations`` this overrides), from :func:`initial_states`; the best is polished
      (:func:`polish_state`) when ``polish``.
    - ``rng``: numpy Generator or int seed (initial states and chains draw from it, in order).

    ``corners``: (4, 2) image points in texture order (:func:`order_corners`), None if no
    restart found a feasible start. ``info``: per-restart best areas and acceptance rates, the
    winning plane state, ``aspect``, and the areas before and after polishing. No sub-pixel
    refinement here: :func:`refine_corners` needs the diffuse image (the stage does both).
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    sched = schedule or Schedule()
    sched = Schedule(iterations, sched.amplitude_start, sched.amplitude_end,
                     sched.temperature_start, sched.temperature_end)
    problem = RectangleProblem.create(mask, K, R_cam_from_world)
    starts = initial_states(problem, restarts, rng)
    results = []
    for start in starts:
        if start is None:
            results.append(None)
            continue
        results.append(anneal_chain(problem, start, sched, rng))
    return finish_annealing(problem, starts, results, polish)


def finish_annealing(problem: RectangleProblem, starts, results, polish=True,
                     start_areas=None):
    """Pick the best restart, polish it and order its corners (shared with the OpenCL fitter).

    ``results``: per restart (state, area, acceptance) or None. ``polish``: True for
    :func:`polish_state`, False for none, or a function state -> state (the OpenCL fitter's).
    ``start_areas``: the starts' areas for the record if known (else evaluated here).
    """
    if start_areas is None:
        start_areas = [None if s is None else problem.evaluate(s) for s in starts]
    info = {"restart_areas": [None if r is None else float(r[1]) for r in results],
            "acceptance": [None if r is None else float(r[2]) for r in results],
            "start_areas": [None if a is None else float(a) for a in start_areas]}
    scored = [(r[1], i) for i, r in enumerate(results) if r is not None]
    if not scored:
        info["aspect"] = None
        return None, 0.0, info
    _, winner = max(scored)
    state = results[winner][0]
    info["winner"] = winner
    info["annealed_area"] = float(results[winner][1])
    if polish:
        state = polish_state(problem, state) if polish is True else polish(state)
    area = problem.evaluate(state)
    info["polished_area"] = float(area) if polish else None
    info["state"] = [float(v) for v in state]
    corners, aspect = order_corners(problem.image_corners(state)[0], problem.H_inv)
    info["aspect"] = aspect
    return corners, float(area), info


# ---------------------------------------------------------------------------- refinement

def _line_intersection(p1, d1, p2, d2):
    """Intersection of lines p1 + s d1 and p2 + t d2, or None if (nearly) parallel."""
    det = d1[0] * (-d2[1]) + d2[0] * d1[1]
    if abs(det) < 1e-9:
        return None
    rhs = p2 - p1
    s = (rhs[0] * (-d2[1]) + d2[0] * rhs[1]) / det
    return p1 + s * d1


def _border_line(p, q, shape, tol: float = 0.75):
    """The image border line (point, direction) that edge p-q runs along (both ends within
    ``tol`` px of it), or None: a sample cut by the border ends exactly at the image's edge."""
    h, w = shape[:2]
    for axis, value in ((0, -0.5), (0, w - 0.5), (1, -0.5), (1, h - 0.5)):
        if abs(p[axis] - value) <= tol and abs(q[axis] - value) <= tol:
            point = np.array(p, dtype=np.float64)
            point[axis] = value
            return point, np.array([0.0, 1.0]) if axis == 0 else np.array([1.0, 0.0])
    return None


def _edge_offsets(m, g, offsets, min_gradient: float, window: int = 6, half: int = 8):
    """Where each profile crosses the material's edge: (found (N,) bool, offset (N,) px).

    ``m``/``g``: (N, S) bilinear mask and gradient-magnitude profiles at ``offsets`` (S,). The
    mask crossing (1 -> 0) nearest the quad's edge, linearly interpolated; within ``window``
    samples of it the gradient's peak; if that is at least ``min_gradient``, the centroid of the
    peak above 30 % of its height within ``half`` samples, computed twice (the second window
    centred on the first centroid, so a peak sampled off-centre is not cut asymmetrically),
    else the mask crossing.
    """
    step = float(offsets[1] - offsets[0])
    count, n = m.shape
    rows = np.arange(count)
    idx = np.arange(n)[None, :]
    cross = (m[:, :-1] >= 0.5) & (m[:, 1:] < 0.5)
    found = cross.any(axis=1)
    k = np.argmin(np.where(cross, np.abs(offsets[:-1])[None, :], np.inf), axis=1)
    drop = m[rows, k] - m[rows, k + 1]
    s_mask = offsets[k] + (m[rows, k] - 0.5) / np.where(drop > 0, drop, 1.0) * step
    k_mask = np.rint((s_mask - offsets[0]) / step).astype(np.intp)
    lo, hi = np.maximum(k_mask - window, 1), np.minimum(k_mask + window, n - 2)
    in_window = (idx >= lo[:, None]) & (idx <= hi[:, None])
    kk = np.argmax(np.where(in_window, g, -np.inf), axis=1)
    peak = g[rows, kk]
    strong = found & (hi > lo) & (peak >= min_gradient)
    above = np.clip(g - 0.3 * peak[:, None], 0.0, None)
    s = offsets[kk].astype(np.float64)
    for _ in range(2):
        centre = np.rint((s - offsets[0]) / step).astype(np.intp)[:, None]
        weight = np.where((idx >= centre - half) & (idx <= centre + half), above, 0.0)
        total = weight.sum(axis=1)
        s = np.where(total > 0, (weight @ offsets) / np.where(total > 0, total, 1.0), s)
    return found, np.where(strong, s, s_mask)


def _gradients(image, blur_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """x and y derivatives of the grey image, Gaussian-blurred first (replicated border)."""
    grey = as_grey(image)
    if blur_sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_sigma, borderType=cv2.BORDER_REPLICATE)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    return gx, gy


def _sample_profiles(maskf, gx, gy, pts, n, origin=(0, 0)):
    """Bilinear mask (outside = material) and directional-derivative profiles at ``pts``
    (N, S, 2) image points, of images whose pixel (0, 0) is image pixel ``origin``."""
    mx = pts[..., 0].astype(np.float32) - np.float32(origin[0])
    my = pts[..., 1].astype(np.float32) - np.float32(origin[1])
    m = cv2.remap(maskf, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=1.0)
    g = np.abs(cv2.remap(gx, mx, my, cv2.INTER_LINEAR) * n[0]
               + cv2.remap(gy, mx, my, cv2.INTER_LINEAR) * n[1])
    return m, g


#: profiles of one edge are sampled in crops about this long (px) along the edge
CROP_LENGTH_PX = 64.0


def _cropped_sampler(image, mask, blur_sigma: float):
    """A ``sample(pts, n) -> (m, g)`` that computes the blurred gradients only in small crops
    round the profiles (a few percent of a 12-Mpx image) instead of the whole image, giving
    the same numbers: a crop is clipped to the image (whose border it then replicates as the
    whole image would), reaches the blur's radius plus the Sobel's and bilinear's pixel beyond
    the profiles, and float32 coordinates minus an integer origin are exact."""
    h, w = mask.shape[:2]
    margin = int(round(4 * max(blur_sigma, 0.0))) + 4

    def sample(pts, n):
        count = len(pts)
        spacing = float(np.linalg.norm(pts[-1, 0] - pts[0, 0])) / max(count - 1, 1)
        per = max(1, int(CROP_LENGTH_PX / max(spacing, 1e-9)))
        ms, gs = [], []
        for k in range(0, count, per):
            chunk = pts[k:k + per]
            ends = chunk[[0, 0, -1, -1], [0, -1, 0, -1]]      # the profiles' grid's corners
            lo = np.floor(ends.min(axis=0)).astype(int) - margin
            hi = np.floor(ends.max(axis=0)).astype(int) + margin + 2
            x0, y0 = min(max(lo[0], 0), w - 1), min(max(lo[1], 0), h - 1)
            x1, y1 = max(min(hi[0], w), x0 + 1), max(min(hi[1], h), y0 + 1)
            gx, gy = _gradients(image[y0:y1, x0:x1], blur_sigma)
            maskf = np.asarray(mask[y0:y1, x0:x1], dtype=np.float32)
            m, g = _sample_profiles(maskf, gx, gy, chunk, n, (x0, y0))
            ms.append(m)
            gs.append(g)
        return np.concatenate(ms), np.concatenate(gs)
    return sample


#: the coverage estimator's local sample / background colours are the profile's means between
#: these distances (px) inside / outside the current edge estimate
COVERAGE_SIDE_PX = (1.0, 2.0)
#: half width (px) of the window whose area places the edge (it holds the blended pixels)
COVERAGE_HALF_WINDOW_PX = 1.0
#: the coverage profiles reach this far (px) beyond the gradient search on either side
COVERAGE_PAD_PX = 3.0
#: least linear sample/background contrast (projected, per channel units) for a coverage profile
COVERAGE_MIN_CONTRAST = 0.01
#: encoded values at or above this are clipped (no longer a linear blend)
CLIP_LEVEL = 0.995


def _coverage_offsets(values, blocked, offsets, start, min_contrast: float = COVERAGE_MIN_CONTRAST,
                      iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel edge positions from the area under each profile: (usable (N,) bool, offset).

    ``values``: (N, S, C) *linear* colour profiles at ``offsets`` (S,) along the outward
    normal, ``blocked`` (N, S) samples that touch a clipped pixel, ``start`` (N,) the first
    estimate. Each pixel is a linear blend ``alpha * s + (1 - alpha) * b`` of the material
    colour ``s`` and the background colour ``b`` (box-filtered pixels), and bilinear
    interpolation keeps that profile's area, so with ``s`` and ``b`` the mean colours
    COVERAGE_SIDE_PX inside and outside the estimate, ``alpha`` each sample's projection onto
    ``s - b``, the edge lies at ``e0 + integral of alpha`` over the window
    ``[e0 - w, e0 + w]`` (w = COVERAGE_HALF_WINDOW_PX, material towards negative offsets).
    That is exact where the window holds the whole transition; the +-1 px window cuts the
    ends of a bilinear ramp when the edge is off a pixel centre (up to 0.03 px), a trade for
    keeping texture next to the edge (a tile's bright rim) out, which wider windows let in
    (simulated scenes: 0.02-0.11 px with +-1, 0.04-0.24 px with +-1.5). A gradient peak
    instead moves with such texture and, in an sRGB-encoded image, with the contrast's sign. Repeated ``iterations``
    times from the new estimate; a profile is unusable where the contrast is below
    ``min_contrast``, a side window is empty, or the window touches a clipped pixel.
    """
    step = float(offsets[1] - offsets[0])
    near, far = COVERAGE_SIDE_PX
    half = COVERAGE_HALF_WINDOW_PX
    s = np.asarray(start, dtype=np.float64).copy()
    usable = np.zeros(len(s), dtype=bool)
    for _ in range(iterations):
        x = offsets[None, :] - s[:, None]
        inner = ((x >= -far) & (x <= -near)).astype(np.float32)
        outer = ((x >= near) & (x <= far)).astype(np.float32)
        n_in, n_out = inner.sum(axis=1), outer.sum(axis=1)
        sample = np.einsum("ns,nsc->nc", inner, values) / np.maximum(n_in, 1)[:, None]
        backgr = np.einsum("ns,nsc->nc", outer, values) / np.maximum(n_out, 1)[:, None]
        d = sample - backgr
        contrast2 = np.einsum("nc,nc->n", d, d)
        alpha = (np.einsum("nsc,nc->ns", values - backgr[:, None, :], d)
                 / np.maximum(contrast2, 1e-12)[:, None])
        # the window as a box of width 2 * half over the samples (fractional weights at its ends)
        weight = np.clip((half - np.abs(x)) / step + 0.5, 0.0, 1.0)
        edge = s - half + (alpha * weight).sum(axis=1) * step
        touched = (blocked & ((x >= -far) & (x <= far))).any(axis=1)
        usable = ((contrast2 >= min_contrast ** 2) & (n_in > 0) & (n_out > 0) & ~touched
                  & np.isfinite(edge))
        s = np.where(usable, edge, s)
    return usable, s


def _value_sampler(values, to_linear, crop: bool, clip_level: float = CLIP_LEVEL):
    """A ``sample(pts) -> (linear (N, S, C), blocked (N, S))`` of the colour image ``values``
    (as encoded) decoded by ``to_linear`` (None: already linear), bilinear, border replicated;
    ``blocked`` where a sample's pixels include a clipped one (any channel >= ``clip_level``).
    ``crop``: decode only crops round the profiles (pointwise decoding and integer crop origins
    give the same numbers as decoding the whole image)."""
    values = np.asarray(values, dtype=np.float32)
    if values.ndim == 2:
        values = values[..., None]
    decode = (lambda v: np.asarray(v, np.float32)) if to_linear is None else to_linear
    h, w = values.shape[:2]

    def remap(image, clipped, pts, origin):
        mx = pts[..., 0].astype(np.float32) - np.float32(origin[0])
        my = pts[..., 1].astype(np.float32) - np.float32(origin[1])
        out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        hit = cv2.remap(clipped, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(pts.shape[:2] + (image.shape[2] if image.ndim == 3 else 1,)), hit > 0

    def clipped_of(encoded):
        return (encoded.max(axis=2) >= clip_level).astype(np.float32)

    if not crop:
        whole, clipped = decode(values), clipped_of(values)
        return lambda pts: remap(whole, clipped, pts, (0, 0))

    def sample(pts):
        ends = pts[[0, 0, -1, -1], [0, -1, 0, -1]]
        lo = np.floor(ends.min(axis=0)).astype(int) - 2
        hi = np.floor(ends.max(axis=0)).astype(int) + 3
        x0, y0 = min(max(lo[0], 0), w - 1), min(max(lo[1], 0), h - 1)
        x1, y1 = max(min(hi[0], w), x0 + 1), max(min(hi[1], h), y0 + 1)
        part = values[y0:y1, x0:x1]
        return remap(np.ascontiguousarray(decode(part)), clipped_of(part), pts, (x0, y0))

    def chunked(pts):
        count = len(pts)
        spacing = float(np.linalg.norm(pts[-1, 0] - pts[0, 0])) / max(count - 1, 1)
        per = max(1, int(CROP_LENGTH_PX / max(spacing, 1e-9)))
        parts = [sample(pts[k:k + per]) for k in range(0, count, per)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    return chunked


def refine_corners(image, mask, corners, search_px: float = 3.0, min_fraction: float = 0.5,
                   min_gradient: float = 0.01, blur_sigma: float = 1.0, crop: bool = False,
                   method: str = "gradient", values=None, to_linear=None):
    """Move each edge of the quad onto the material's edge, sub-pixel: ``(corners, info)``.

    The annealed quad is the largest one whose outline pixels are material, so it sits up to a
    pixel inside the true edge (and, with a noisy IMU orientation, its edges may be slightly
    turned). For each edge, profiles along its outward normal (``+-search_px``, 0.25 px steps)
    at points between 8 % and 92 % of its length look for the mask's transition (bilinear mask
    crossing 0.5; pixels outside the image count as material) and, within 1.5 px of it, the peak
    of the image's directional derivative (grey, Gaussian ``blur_sigma``, Sobel, bilinear
    profile), located by the centroid of the peak above 30 % of its height within 2 px
    (:func:`_edge_offsets`: within 0.02 px for a step edge, where a parabola through a bilinear
    profile is off by up to 0.28 px); the mask crossing when the peak is weaker than
    ``min_gradient`` per px.
    A robust (Huber) line through those points replaces the edge when at least ``min_fraction``
    of the profiles found a transition (an edge that follows a notch or the image border keeps
    its place, and one along the image border snaps onto the border line x = -0.5, W - 0.5 or
    y = -0.5, H - 0.5: a cut sample ends at the image's edge); corners are the intersections of
    consecutive lines. The whole refinement is
    dropped if a corner would move more than ``2 * search_px``.

    ``method="coverage"``: the gradient's points are only the first estimate; each profile,
    extended by COVERAGE_PAD_PX on both sides, of ``values`` (the colour image, ``image`` if
    None) decoded to linear radiance by ``to_linear`` (None: already linear) places the edge
    where its area says (:func:`_coverage_offsets`), and those points are fitted instead when at
    least ``min_fraction`` of the profiles give one within 1.5 px of the first estimate (else
    the gradient's points are).

    ``crop``: compute the gradients (and decode the values) only round the profiles
    (:func:`_cropped_sampler`, :func:`_value_sampler`: the same result, several times faster on
    large images); the reference differentiates the whole image.
    """
    if method not in ("gradient", "coverage"):
        raise ValueError(f"unknown edge refinement method {method!r}")
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    img = np.asarray(image, dtype=np.float32)
    coverage = method == "coverage"
    if coverage:
        sample_values = _value_sampler(img if values is None else values, to_linear, crop)
        pad = np.arange(0.25, COVERAGE_PAD_PX + 1e-9, 0.25)
    if crop:
        sample = _cropped_sampler(img, np.asarray(mask), blur_sigma)
    else:
        maskf = np.asarray(mask, dtype=np.float32)
        gx, gy = _gradients(img, blur_sigma)

        def sample(pts, n):
            return _sample_profiles(maskf, gx, gy, pts, n)
    centre = c.mean(axis=0)
    offsets = np.arange(-search_px, search_px + 1e-9, 0.25)
    lines, edges_info = [], []
    for i in range(4):
        p, q = c[i], c[(i + 1) % 4]
        d = (q - p) / np.linalg.norm(q - p)
        n = np.array([d[1], -d[0]])
        if np.dot(n, (p + q) / 2 - centre) < 0:
            n = -n
        length = float(np.linalg.norm(q - p))
        count = int(np.clip(length, 8, 600))
        t = np.linspace(0.08, 0.92, count)
        base = p + t[:, None] * (q - p)
        pts = base[:, None, :] + offsets[None, :, None] * n
        m, g = sample(pts, n)
        hit, s_edge = _edge_offsets(m, g, offsets, min_gradient)
        found = base[hit] + s_edge[hit, None] * n
        fraction = float(hit.mean())
        entry = {"profiles": count, "fraction": round(fraction, 3), "refined": False}
        if coverage and fraction >= min_fraction:
            wide = np.concatenate([offsets[0] - pad[::-1], offsets, offsets[-1] + pad])
            linear, blocked = sample_values(base[:, None, :] + wide[None, :, None] * n)
            usable, s_cov = _coverage_offsets(linear, blocked, wide, s_edge)
            usable &= hit & (np.abs(s_cov - s_edge) <= 1.5)
            entry["coverage_fraction"] = round(float(usable.mean()), 3)
            if usable.mean() >= min_fraction and usable.sum() >= 4:
                found = base[usable] + s_cov[usable, None] * n
                entry["estimator"] = "coverage"
            else:
                entry["estimator"] = "gradient"
        if fraction >= min_fraction and len(found) >= 4:
            vx, vy, x0, y0 = cv2.fitLine(np.asarray(found, np.float32), cv2.DIST_HUBER, 0,
                                         0.01, 0.01).ravel()
            direction = np.array([vx, vy], np.float64)
            point = np.array([x0, y0], np.float64)
            shift = float(np.dot(point - (p + q) / 2, n))
            turn = abs(float(direction[0] * d[1] - direction[1] * d[0]))
            if abs(shift) <= search_px and turn < math.sin(math.radians(5)):
                lines.append((point, direction))
                entry.update(refined=True, shift_px=round(shift, 3))
                edges_info.append(entry)
                continue
        border = _border_line(p, q, np.shape(mask))
        if border is not None:
            entry["on_image_border"] = True
            lines.append(border)
        else:
            lines.append((p, d))
        edges_info.append(entry)
    refined = []
    for i in range(4):
        x = _line_intersection(*lines[(i - 1) % 4], *lines[i])
        refined.append(c[i] if x is None else x)
    refined = np.array(refined)
    moves = np.linalg.norm(refined - c, axis=1)
    info = {"edges": edges_info, "corner_moves_px": [round(float(v), 3) for v in moves]}
    if not np.all(np.isfinite(refined)) or moves.max() > 2 * search_px:
        info["rejected"] = "a corner would move more than 2 * search_px"
        return c, info
    return refined, info


# ---------------------------------------------------------------------------- the stage

FITTER_PARAMS = (
    Param("restarts", "int", 7, "independent annealing restarts (the paper: 7)", minimum=1,
          maximum=1000),
    Param("iterations", "int", 200, "annealing steps per restart (the paper: 200)", minimum=1,
          maximum=1_000_000),
    Param("amplitude_start", "float", 0.25,
          "first step size, relative to the rectangle's size", minimum=1e-6),
    Param("amplitude_end", "float", 0.002, "last step size, relative", minimum=1e-6),
    Param("temperature_start", "float", 0.01,
          "first temperature: relative area loss accepted with probability 1/e", minimum=1e-9),
    Param("temperature_end", "float", 1e-4, "last temperature", minimum=1e-9),
    Param("polish", "bool", True,
          "push each edge of the best rectangle out to the constraint (bisection)"),
    Param("use_orientation", "bool", True,
          "project from the reference frame's IMU orientation (false: fronto-parallel)"),
    Param("refine", "bool", True, "refine the corners to the image's edges, sub-pixel"),
    Param("refine_search_px", "float", 3.0,
          "how far (px, for a 1280-px image; scaled with the image size) refinement looks "
          "for an edge on either side of the fitted one",
          minimum=0.5),
    Param("refine_image", "str", "diffuse",
          "image whose edges the refinement finds: diffuse (the composite) or reference (the "
          "reference frame itself, unresampled: a minimum over warped frames loses the "
          "blended edge pixels to the darker side)", choices=("diffuse", "reference")),
    Param("refine_method", "str", "gradient",
          "gradient: the directional derivative's peak; coverage: where each edge profile's "
          "area in linear radiance puts the edge (unbiased by texture at the edge and by the "
          "contrast's sign)", choices=("gradient", "coverage")),
    Param("tone_curve", "str", "auto", "the images' encoding for refine_method coverage: "
          "srgb, linear, or auto (sensor block, else linear for float frames)",
          choices=("auto", "srgb", "linear")),
)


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
        ctx.warn(f"the reference orientation puts the camera {degrees:.0f} degrees above the "
                 "plane; fitting fronto-parallel instead")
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
            ctx.warn(f"the reference frame is {frame.shape[1]}x{frame.shape[0]}, the diffuse "
                     f"image {image.shape[1]}x{image.shape[0]}; refining on the diffuse image")
        else:
            image, source = frame, "reference frame"
    options = {"method": p.get("refine_method", "gradient")}
    if options["method"] == "coverage":
        tone = tone_curve_for(capture.metadata, capture.bit_depth, p.get("tone_curve", "auto"))
        options["to_linear"] = tone.to_linear
        source += f", {tone.name} decoded"
    return image, options, source


def schedule_from(params) -> Schedule:
    return Schedule(int(params["iterations"]), float(params["amplitude_start"]),
                    float(params["amplitude_end"]), float(params["temperature_start"]),
                    float(params["temperature_end"]))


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
        cv2.circle(pic, tuple(int(v) for v in pts[0]), 4 * thick << shift, (0, 0, 255), thick,
                   cv2.LINE_AA, shift)
    return pic


class AnnealingFitter(Stage):
    """``fitter.annealing``: the reference (numpy) rectangle fitter; see the module doc."""

    name = "fitter.annealing"
    summary = "largest projected rectangle inside the mask (simulated annealing), edges refined"
    inputs = {"capture": Capture, "diffuse": Image, "mask": Mask}
    outputs = {"quad": Quad}
    params = FITTER_PARAMS
    version = "1"

    def run(self, ctx, capture, diffuse, mask):
        m = np.asarray(mask.mask, dtype=bool)
        if diffuse.pixels.shape[:2] != m.shape:
            raise StageError(f"{ctx.stage_id}: the mask is {m.shape[1]}x{m.shape[0]} but the "
                             f"diffuse image is {diffuse.pixels.shape[1]}x"
                             f"{diffuse.pixels.shape[0]}", capture.yaml_path,
                             fix="give the fitter the segmenter's mask of this diffuse image")
        K, R, source = capture_geometry(ctx, capture, m.shape)
        ctx.record["projection"] = source
        problem = RectangleProblem.create(m, K, R)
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
        return [None if s is None else anneal_chain(problem, s, sched, ctx.rng)
                for s in ctx.progress(starts, len(starts), f"{ctx.stage_id}: annealing")]

    def polish(self, ctx, problem, state):
        """:func:`polish_state` (overridden by the OpenCL fitter)."""
        return polish_state(problem, state)

    def finish(self, ctx, capture, diffuse, problem, starts, results) -> Quad:
        polisher = (lambda s: self.polish(ctx, problem, s)) if ctx.params["polish"] else False
        corners, area, info = finish_annealing(problem, starts, results, polisher,
                                               self.start_areas(problem, starts))
        ctx.record.update(jsonable({k: info[k] for k in ("restart_areas", "acceptance",
                                                         "start_areas", "annealed_area",
                                                         "polished_area") if k in info}))
        if corners is None:
            ctx.debug("quad", quad_picture(problem.mask, None))
            raise StageError(f"{ctx.stage_id}: no rectangle fits inside the sample mask (the mask "
                             f"covers {problem.mask.mean():.1%} of the image)", capture.yaml_path,
                             fix="check the segmenter's mask (debug picture) or relax its "
                                 "threshold")
        ctx.record["area_px"] = area
        ctx.record["annealed_corners"] = corners.tolist()
        refine_info = None
        if ctx.params["refine"]:
            search = refine_search_radius(ctx.params["refine_search_px"], problem.mask.shape)
            image, options, source = edge_source(ctx, capture, diffuse)
            refined, refine_info = self.refine(image, problem, corners, search, **options)
            refine_info["search_px"] = round(search, 3)
            refine_info["image"] = source
            refine_info["method"] = options["method"]
            moved = float(np.abs(refined - corners).max())
            ctx.record["refine"] = jsonable(refine_info | {"moved": moved > 1e-6,
                                                          "max_move_px": round(moved, 4)})
            corners, aspect = order_corners(refined, problem.H_inv)
        else:
            ctx.record["refine"] = {"moved": False, "skipped": "refine: false"}
            aspect = info["aspect"]
        ctx.record["corners"] = corners.tolist()
        ctx.record["aspect"] = aspect
        if ctx.debug_enabled:
            start_quads = [problem.image_corners(s)[0] for s in starts if s is not None]
            ctx.debug("quad", quad_picture(problem.mask, corners, start_quads))
        return Quad(corners=corners, aspect=aspect,
                    info=jsonable({"area_px": area, "projection": ctx.record["projection"],
                                   "refined": refine_info is not None}))
