"""Sub-pixel refinement of the fitted quad's edges (:func:`refine_corners`): each edge is moved
onto the image's gradient peak (``gradient``) or onto the 50 % crossing of the material's
coverage (``coverage``), along profiles across it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from difftex.imaging import as_grey

from .rectangle import signed_area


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
    m = cv2.remap(maskf, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
    g = np.abs(
        cv2.remap(gx, mx, my, cv2.INTER_LINEAR) * n[0]
        + cv2.remap(gy, mx, my, cv2.INTER_LINEAR) * n[1]
    )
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
            chunk = pts[k : k + per]
            ends = chunk[[0, 0, -1, -1], [0, -1, 0, -1]]  # the profiles' grid's corners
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


def _coverage_offsets(
    values,
    blocked,
    offsets,
    start,
    min_contrast: float = COVERAGE_MIN_CONTRAST,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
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
    instead moves with such texture and, in an sRGB-encoded image, with the contrast's sign.
    Repeated ``iterations``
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
        alpha = (
            np.einsum("nsc,nc->ns", values - backgr[:, None, :], d)
            / np.maximum(contrast2, 1e-12)[:, None]
        )
        # the window as a box of width 2 * half over the samples (fractional weights at its ends)
        weight = np.clip((half - np.abs(x)) / step + 0.5, 0.0, 1.0)
        edge = s - half + (alpha * weight).sum(axis=1) * step
        touched = (blocked & ((x >= -far) & (x <= far))).any(axis=1)
        usable = (
            (contrast2 >= min_contrast**2) & (n_in > 0) & (n_out > 0) & ~touched & np.isfinite(edge)
        )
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
        parts = [sample(pts[k : k + per]) for k in range(0, count, per)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    return chunked


#: the coarse (free quadrilateral) step's first band round each annealed edge: this fraction of
#: the quad's longest edge, and at least QUAD_BAND_SEARCH times the fine search
QUAD_BAND_FRACTION = 0.05
QUAD_BAND_SEARCH = 2.0
#: the second pass keeps the boundary points within this many px (and at least half the fine
#: search) of the first pass's lines
QUAD_REFIT_BAND_PX = 2.0
#: boundary points within this fraction of an edge's length of either corner are left out (the
#: mask's corners are rounded, and a corner's points belong to both edges)
QUAD_END_FRACTION = 0.1
#: least share of an edge's expected boundary points a line needs (else the edge keeps its place)
QUAD_MIN_SUPPORT = 0.3
#: the outline ring's mask fraction at or above which a coarse quad is accepted even when the
#: annealed quad's was higher
QUAD_RING_ACCEPT = 0.98
#: the ring lies this fraction of the fine search inside the quad's edges (at least 1 px: 1 px
#: for images up to 1280 px wide, the mask's ragged boundary growing with the image)
QUAD_RING_INSET = 1.0 / 3.0


def _boundary_points(mask) -> np.ndarray:
    """Sub-pixel points (N, 2) on the boundary of the mask's largest component, holes filled:
    the midpoint of every pair of 4-neighbour pixels of which one is material, the other not.

    The mask holds the pixels whose centres lie inside the material, so the edge crosses the
    segment between such a pair's centres; for an edge at a uniformly random sub-pixel offset
    the midpoint is unbiased (a pixel contour's centres lie half a pixel inside on average).
    The image's border gives no points: a sample cut by it has no boundary there.
    """
    mask8 = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    contours, _ = cv2.findContours(mask8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    x, y, w, h = cv2.boundingRect(max(contours, key=cv2.contourArea))
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    solid = np.zeros(
        (min(y + h + 1, mask8.shape[0]) - y0, min(x + w + 1, mask8.shape[1]) - x0), np.uint8
    )
    cv2.drawContours(
        solid, [max(contours, key=cv2.contourArea)], -1, 1, cv2.FILLED, offset=(-x0, -y0)
    )
    sy, sx = np.nonzero(solid[:, 1:] != solid[:, :-1])
    ty, tx = np.nonzero(solid[1:, :] != solid[:-1, :])
    return np.concatenate(
        [
            np.column_stack([sx + x0 + 0.5, sy + y0]),
            np.column_stack([tx + x0, ty + y0 + 0.5]),
        ]
    ).astype(np.float64)


def _quad_lines(corners):
    """Per edge i (corner i -> i + 1): (start, unit direction, outward normal, length)."""
    centre = corners.mean(axis=0)
    out = []
    for i in range(4):
        p, q = corners[i], corners[(i + 1) % 4]
        length = float(np.linalg.norm(q - p))
        d = (q - p) / max(length, 1e-12)
        n = np.array([d[1], -d[0]])
        if np.dot(n, (p + q) / 2 - centre) < 0:
            n = -n
        out.append((p, d, n, length))
    return out


def _assign_to_edges(points, corners, band: float, end: float):
    """Per edge, the boundary points within ``band`` px of its line, between ``end`` and
    ``1 - end`` of its length, and nearer to it than to any other edge so placed."""
    lines = _quad_lines(corners)
    dist = np.full((len(points), 4), np.inf)
    for i, (p, d, n, length) in enumerate(lines):
        rel = points - p
        t = rel @ d / max(length, 1e-12)
        s = np.abs(rel @ n)
        dist[:, i] = np.where((t >= end) & (t <= 1 - end) & (s <= band), s, np.inf)
    nearest = np.argmin(dist, axis=1)
    ok = np.isfinite(dist[np.arange(len(points)), nearest])
    return [points[ok & (nearest == i)] for i in range(4)], lines


def _ring_fraction(mask, corners, inset: float = 1.0) -> float:
    """Share of material under the quad's outline moved ``inset`` px inwards (points about 1 px
    apart along every edge, nearest pixel; outside the image counts as material, as for the
    annealing's outline): 1 for a quad with no background just inside its edges."""
    h, w = np.shape(mask)[:2]
    values = []
    for p, d, n, length in _quad_lines(corners):
        t = np.linspace(0.0, 1.0, max(int(length), 2))
        pts = p + (t * length)[:, None] * d - inset * n
        ix, iy = np.rint(pts[:, 0]).astype(np.intp), np.rint(pts[:, 1]).astype(np.intp)
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        v = np.ones(len(pts))
        v[inside] = np.asarray(mask)[iy[inside], ix[inside]]
        values.append(v)
    return float(np.concatenate(values).mean())


def _convex(corners) -> bool:
    """Whether the quad turns the same way at every corner (strictly)."""
    c = np.asarray(corners)
    e = np.roll(c, -1, axis=0) - c
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def coarse_quad(mask, corners, search_px: float = 3.0):
    """The four edges fitted as free lines to the mask's boundary: ``(corners, info)``.

    A projected rectangle from a wrong orientation cannot reach all four corners of the sample
    (one ends several px inside it), and the fine refinement's short search cannot close that,
    so before it each edge becomes a robust (Huber) line through the boundary points
    (:func:`_boundary_points`) assigned to it (:func:`_assign_to_edges`: within a band of
    QUAD_BAND_FRACTION of the quad's longest edge, at least QUAD_BAND_SEARCH x ``search_px``,
    10-90 % of its length), fitted again to the points within QUAD_REFIT_BAND_PX of that line
    (a notch, or background mistaken for material, farther out no longer pulls it), and
    consecutive lines intersect. An edge with too few points (one along the image border)
    keeps its place. Accepted (``info["accepted"]``) only if the new quad is convex with the
    same winding, each new edge's ends lie within the band of the old edge, and the mask
    fraction just inside its outline (:func:`_ring_fraction`, QUAD_RING_INSET of the search, at
    least 1 px, inside) is at least the annealed quad's or QUAD_RING_ACCEPT: it must not take
    in background the annealed quad kept out (a notch, or a mask whose outline is no
    quadrilateral, as a minimum over misaligned frames makes it). Otherwise the input corners
    come back.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    points = _boundary_points(mask)
    lengths = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    band = max(QUAD_BAND_FRACTION * float(lengths.max()), QUAD_BAND_SEARCH * float(search_px))
    refit = max(QUAD_REFIT_BAND_PX, 0.5 * float(search_px))
    info = {"band_px": round(band, 3), "accepted": False}
    assigned, lines = _assign_to_edges(points, c, band, QUAD_END_FRACTION)
    fitted, counts = [], []
    for (p, d, n, length), pts in zip(lines, assigned, strict=True):
        # crack points per px of edge: |nx| + |ny| (one per row and one per column crossed)
        expected = (1 - 2 * QUAD_END_FRACTION) * length * (abs(n[0]) + abs(n[1]))
        line = None
        for _ in range(2):
            if len(pts) < max(8, QUAD_MIN_SUPPORT * expected):
                line = None
                break
            vx, vy, x0, y0 = cv2.fitLine(
                np.asarray(pts, np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01
            ).ravel()
            line = (np.array([x0, y0], np.float64), np.array([vx, vy], np.float64))
            normal = np.array([-line[1][1], line[1][0]])
            near = np.abs((pts - line[0]) @ normal) <= refit
            pts = pts[near]
        counts.append(int(len(pts)) if line is not None else 0)
        fitted.append(line if line is not None else (p, d))
    info["points"] = counts
    new = []
    for i in range(4):
        x = _line_intersection(*fitted[(i - 1) % 4], *fitted[i])
        new.append(c[i] if x is None else x)
    new = np.array(new)
    info["corner_moves_px"] = [round(float(v), 3) for v in np.linalg.norm(new - c, axis=1)]
    if not np.all(np.isfinite(new)) or not _convex(new) or signed_area(new) * signed_area(c) <= 0:
        info["rejected"] = "not a convex quad of the same winding"
        return c, info
    for i, (p, d, n, length) in enumerate(lines):
        ends = np.array([new[i], new[(i + 1) % 4]])
        if np.abs((ends - p) @ n).max() > band or np.abs((ends - p) @ d - [0, length]).max() > band:
            info["rejected"] = f"edge {i} leaves its band"
            return c, info
    inset = max(1.0, QUAD_RING_INSET * float(search_px))
    ring_old, ring_new = _ring_fraction(mask, c, inset), _ring_fraction(mask, new, inset)
    info["ring_fraction"] = [round(ring_old, 4), round(ring_new, 4)]
    if ring_new < ring_old and ring_new < QUAD_RING_ACCEPT:
        info["rejected"] = "more background inside its outline than the annealed quad's"
        return c, info
    info["accepted"] = True
    return new, info


def refine_corners(
    image,
    mask,
    corners,
    search_px: float = 3.0,
    min_fraction: float = 0.5,
    min_gradient: float = 0.01,
    blur_sigma: float = 1.0,
    crop: bool = False,
    method: str = "gradient",
    values=None,
    to_linear=None,
    quad: bool = False,
    retry_factor: float = 1.0,
):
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
    consecutive lines. An edge not placed so (too few crossings, or a line beyond the search)
    is searched once more, ``retry_factor`` times as far (1: not again). The whole refinement
    is dropped if a corner would move more than twice the widest search an edge was placed
    with.

    ``method="coverage"``: the gradient's points are only the first estimate; each profile,
    extended by COVERAGE_PAD_PX on both sides, of ``values`` (the colour image, ``image`` if
    None) decoded to linear radiance by ``to_linear`` (None: already linear) places the edge
    where its area says (:func:`_coverage_offsets`), and those points are fitted instead when at
    least ``min_fraction`` of the profiles give one within 1.5 px of the first estimate (else
    the gradient's points are).

    ``crop``: compute the gradients (and decode the values) only round the profiles
    (:func:`_cropped_sampler`, :func:`_value_sampler`: the same result, several times faster on
    large images); the reference differentiates the whole image.

    ``quad``: first fit the four edges as free lines to the mask's boundary
    (:func:`coarse_quad`, ``info["quad"]``) and refine from there
    (:func:`_refine_from_coarse_quad`).
    """
    if method not in ("gradient", "coverage"):
        raise ValueError(f"unknown edge refinement method {method!r}")
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    if quad:
        return _refine_from_coarse_quad(
            image,
            mask,
            c,
            search_px,
            dict(
                min_fraction=min_fraction,
                min_gradient=min_gradient,
                blur_sigma=blur_sigma,
                crop=crop,
                method=method,
                values=values,
                to_linear=to_linear,
                retry_factor=retry_factor,
            ),
        )
    img = np.asarray(image, dtype=np.float32)
    coverage = method == "coverage"
    if coverage:
        sample_values = _value_sampler(img if values is None else values, to_linear, crop)
    if crop:
        sample = _cropped_sampler(img, np.asarray(mask), blur_sigma)
    else:
        maskf = np.asarray(mask, dtype=np.float32)
        gx, gy = _gradients(img, blur_sigma)

        def sample(pts, n):
            return _sample_profiles(maskf, gx, gy, pts, n)

    centre = c.mean(axis=0)
    lines, edges_info = [], []
    widest = search_px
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
        # with retry_factor > 1, an edge not placed at search_px (most profiles find no mask
        # crossing, or the line through them lies beyond the search) is looked for once more,
        # that many times as far: the annealed rectangle, turned by a noisy IMU orientation,
        # can lie farther than that inside the outline along part of an edge (5 MP, 16 spp:
        # 6.7 px at one end of the top edge against a 6.1 px search)
        reaches = (search_px, retry_factor * search_px) if retry_factor > 1 else (search_px,)
        for reach in reaches:
            line, entry = _place_edge(
                sample,
                sample_values if coverage else None,
                base,
                n,
                d,
                (p + q) / 2,
                reach,
                min_fraction,
                min_gradient,
            )
            entry = {"profiles": count, **entry}
            if reach > search_px:
                entry["search_px"] = round(reach, 3)
            if line is not None:
                break
        if line is not None:
            widest = max(widest, reach)
            lines.append(line)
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
    if not np.all(np.isfinite(refined)) or moves.max() > 2 * widest:
        info["rejected"] = "a corner would move more than twice the search"
        return c, info
    return refined, info


def _place_edge(
    sample, sample_values, base, n, d, middle, reach, min_fraction, min_gradient
) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict]:
    """One edge of :func:`refine_corners` searched ``reach`` px either side along ``n``:
    ``((point, direction) of its line, or None when it is not placed, the record)``.
    ``sample_values``: the coverage method's sampler (None: the gradient's points)."""
    offsets = np.arange(-reach, reach + 1e-9, 0.25)
    m, g = sample(base[:, None, :] + offsets[None, :, None] * n, n)
    hit, s_edge = _edge_offsets(m, g, offsets, min_gradient)
    found = base[hit] + s_edge[hit, None] * n
    fraction = float(hit.mean())
    entry = {"fraction": round(fraction, 3), "refined": False}
    if sample_values is not None and fraction >= min_fraction:
        pad = np.arange(0.25, COVERAGE_PAD_PX + 1e-9, 0.25)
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
    if fraction < min_fraction or len(found) < 4:
        return None, entry
    vx, vy, x0, y0 = cv2.fitLine(
        np.asarray(found, np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01
    ).ravel()
    direction = np.array([vx, vy], np.float64)
    point = np.array([x0, y0], np.float64)
    shift = float(np.dot(point - middle, n))
    turn = abs(float(direction[0] * d[1] - direction[1] * d[0]))
    if abs(shift) > reach or turn >= math.sin(math.radians(5)):
        return None, entry
    entry.update(refined=True, shift_px=round(shift, 3))
    return (point, direction), entry


def _refine_from_coarse_quad(image, mask, corners, search_px: float, options: dict):
    """:func:`refine_corners` with ``quad``: from the coarse quad (:func:`coarse_quad`) when it is
    accepted, else from ``corners`` as without it.

    From an accepted coarse quad the profiles start at its edges (a rectangle projected with a
    wrong orientation can be several px off at one corner, beyond the short search), and the
    fine pass runs twice, the second from the first's lines: one pass places an edge to about
    0.1 px depending on where its profiles start (on sun_clipped's reference frame, from the
    true corners: 0.15 px at one corner; a second pass 0.02 px), and the annealed quad the
    single pass starts from without ``quad`` is no closer. A second pass that fails, or moves a
    corner more than ``2 * search_px`` from the coarse quad, is dropped.
    """
    start, coarse_info = coarse_quad(mask, corners, search_px)
    refined, info = refine_corners(image, mask, start, search_px, **options)
    passes = 1
    if coarse_info["accepted"] and "rejected" not in info:
        again, again_info = refine_corners(image, mask, refined, search_px, **options)
        moves = np.linalg.norm(again - start, axis=1)
        if "rejected" not in again_info and moves.max() <= 2 * search_px:
            refined, info, passes = again, again_info, 2
    info["quad"] = coarse_info
    info["fine_passes"] = passes
    return refined, info
