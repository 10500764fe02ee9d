"""Simulated annealing of the projected rectangle inside the mask: start candidates, the
annealing chain, edge pushing and polish, and the corner order of the result
(:func:`anneal_rectangle`, the reference implementation of ``fitter.annealing``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.geometry import project_with_depth

from .rectangle import MOVE_COUNT, RectangleProblem, move_edge, propose, rotate_inside, signed_area


def _as_uint8(mask) -> np.ndarray:
    """A bool mask as 0/1 uint8 for OpenCV (a view, no copy, of a contiguous bool array)."""
    return np.ascontiguousarray(mask, dtype=bool).view(np.uint8)


def _contour_on_plane(problem: RectangleProblem) -> tuple[np.ndarray, np.ndarray]:
    """The mask's largest outer contour as a polygon on the plane: (vertices (N, 2), on_border
    (N,)), the pixel contour simplified first (Douglas-Peucker, 1.5 px) so that its sides are
    long, straight chords; ``on_border`` marks vertices on the image's outermost pixels (a cut
    by the border, not an edge of the sample)."""
    contours, _ = cv2.findContours(
        _as_uint8(problem.mask), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    contour = max(contours, key=cv2.contourArea)
    pix = cv2.approxPolyDP(contour, 1.5, True).reshape(-1, 2).astype(np.float64)
    on_border = (
        (pix[:, 0] <= 0)
        | (pix[:, 1] <= 0)
        | (pix[:, 0] >= problem.width - 1)
        | (pix[:, 1] >= problem.height - 1)
    )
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
    angle4 = 4.0 * np.arctan2(sides[:, 1], sides[:, 0])  # period 90 deg -> 360 deg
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
    return np.array(
        [centre[0], centre[1], 0.5 * (pu.max() - pu.min()), 0.5 * (pv.max() - pv.min()), theta]
    )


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


def start_candidates(
    problem: RectangleProblem, restarts: int, rng: np.random.Generator
) -> StartCandidates:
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


def anneal_chain(
    problem: RectangleProblem, state, schedule: Schedule, rng: np.random.Generator
) -> tuple[np.ndarray, float, float]:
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


def push_edges(
    problem: RectangleProblem, state, passes: int = 2, bisections: int = 14
) -> np.ndarray:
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
                candidate = push_edges(
                    problem, rotate_inside(state, sign * math.radians(degrees)), bisections=10
                )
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
    return best, plane_aspect(best, H_inv)


def plane_aspect(corners, H_inv) -> float:
    """Metric width / height on the plane of a quad in texture order (``H_inv``: image ->
    plane): the mean of its top and bottom edges over the mean of its sides."""
    plane = project_with_depth(H_inv, np.asarray(corners, dtype=np.float64).reshape(4, 2))[0]
    width = 0.5 * (np.linalg.norm(plane[1] - plane[0]) + np.linalg.norm(plane[2] - plane[3]))
    height = 0.5 * (np.linalg.norm(plane[3] - plane[0]) + np.linalg.norm(plane[2] - plane[1]))
    return float(width / height)


# ---------------------------------------------------------------------------- reference


def anneal_rectangle(
    mask,
    K,
    R_cam_from_world=None,
    restarts: int = 7,
    iterations: int = 200,
    rng=None,
    schedule: Schedule | None = None,
    polish: bool = True,
):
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
    sched = Schedule(
        iterations,
        sched.amplitude_start,
        sched.amplitude_end,
        sched.temperature_start,
        sched.temperature_end,
    )
    problem = RectangleProblem.create(mask, K, R_cam_from_world)
    starts = initial_states(problem, restarts, rng)
    results = []
    for start in starts:
        if start is None:
            results.append(None)
            continue
        results.append(anneal_chain(problem, start, sched, rng))
    return finish_annealing(problem, starts, results, polish)


def finish_annealing(problem: RectangleProblem, starts, results, polish=True, start_areas=None):
    """Pick the best restart, polish it and order its corners (shared with the OpenCL fitter).

    ``results``: per restart (state, area, acceptance) or None. ``polish``: True for
    :func:`polish_state`, False for none, or a function state -> state (the OpenCL fitter's).
    ``start_areas``: the starts' areas for the record if known (else evaluated here).
    """
    if start_areas is None:
        start_areas = [None if s is None else problem.evaluate(s) for s in starts]
    info = {
        "restart_areas": [None if r is None else float(r[1]) for r in results],
        "acceptance": [None if r is None else float(r[2]) for r in results],
        "start_areas": [None if a is None else float(a) for a in start_areas],
    }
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
