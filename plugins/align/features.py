"""Features and homographies of the matcher stages: detection at a working resolution,
the reference's descriptor index, Lowe's ratio test, the robust homography fit and guided
re-matching (:func:`align_to_reference`: one frame against precomputed reference features).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from difftex.geometry import homography_defect, project_points, resize_transform
from difftex.imaging import as_grey

#: robust estimators of cv2.findHomography by parameter value
ESTIMATORS = {
    "ransac": cv2.RANSAC,
    "lmeds": cv2.LMEDS,
    "rho": cv2.RHO,
    "usac_default": cv2.USAC_DEFAULT,
    "usac_parallel": cv2.USAC_PARALLEL,
    "usac_fast": cv2.USAC_FAST,
    "usac_accurate": cv2.USAC_ACCURATE,
    "usac_prosac": cv2.USAC_PROSAC,
    "usac_magsac": cv2.USAC_MAGSAC,
}


@dataclass
class Features:
    """Keypoints of one image: ``points`` in full-resolution pixels (N, 2) float64, ``points_work``
    in working-resolution pixels (for drawing), ``descriptors`` (N, D), and the working image."""

    points: np.ndarray
    points_work: np.ndarray
    descriptors: np.ndarray | None
    responses: np.ndarray
    work_image: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class MatchConfig:
    """Everything :func:`align_to_reference` needs besides the images (the stage's params)."""

    ratio: float = 0.75
    estimator: str = "ransac"
    ransac_threshold: float = 3.0
    min_inliers: int = 15
    max_iters: int = 2000
    confidence: float = 0.995
    max_scale: float = 8.0
    seed: int = 0
    rematch: bool = True
    rematch_radius: float = 0.01
    rematch_from: int = 6
    rematch_min_inliers: int = 30


@dataclass
class FrameAlignment:
    """Result for one frame: ``H`` (None if no homography was estimated), ``reason`` (None if
    usable), ``info`` (JSON-able numbers), ``inliers`` (K, 2) index pairs frame -> reference."""

    H: np.ndarray | None
    reason: str | None
    info: dict
    inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    #: the inliers' positions (:meth:`inlier_points`) once the matcher has taken them
    points: np.ndarray | None = None

    def inlier_points(
        self, frame: Features, reference: Features, limit: int | None = None
    ) -> np.ndarray:
        """The inlier matches as float32 (K, 4) rows (frame x, y, reference x, y), what
        :class:`~difftex.artifacts.Alignment` carries; at most ``limit`` of them, spread
        evenly over the list (a median over a thousand is as good as over all)."""
        pairs = self.inliers
        if limit is not None and len(pairs) > limit:
            pairs = pairs[np.linspace(0, len(pairs) - 1, limit).astype(np.int64)]
        return np.column_stack([frame.points[pairs[:, 0]], reference.points[pairs[:, 1]]]).astype(
            np.float32
        )


#: contrast "clahe": OpenCV's clip limit (times the mean of a tile's histogram) and the tile
#: size in working pixels (8 x 8 tiles on a 640 px image)
CLAHE_CLIP = 4.0
CLAHE_TILE_PX = 80


def working_grey(
    image: np.ndarray, working_size: int | None, contrast: str = "stretch"
) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (BGR float [0,1], or its grey already) as the uint8 grey picture features are
    found on, and the 3 x 3 map from full-resolution to working pixels.

    Downscaled (``INTER_AREA``, never enlarged) so the long side is ``working_size``.
    ``contrast="stretch"`` maps the 1st..99th grey percentile to 0..255 first: detectors threshold
    absolute contrast, and a dim, low-contrast material (bare concrete) otherwise yields a handful
    of features; a linear stretch moves no edge, so positions are unaffected.
    ``contrast="clahe"`` equalises contrast locally instead (:data:`CLAHE_CLIP`, tiles of about
    :data:`CLAHE_TILE_PX`): where a glint or a bright background sets the percentiles, a
    global stretch leaves the material's own texture as faint as before (varnished wood in sun:
    11 SIFT features as is, 17 stretched, 441 equalised). The map is monotonic within a tile
    and smooth between tiles, so an edge's position moves little; it does amplify noise, so it
    is not the default.
    """
    grey = as_grey(image)
    height, width = grey.shape
    size = (width, height)
    if working_size is not None and max(width, height) > working_size:
        scale = working_size / max(width, height)
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    if contrast == "stretch":
        lo, hi = np.percentile(grey[::4, ::4], (1.0, 99.0))
        if hi - lo > 1e-6:
            grey = (grey - lo) * (1.0 / (hi - lo))
    grey8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if contrast == "clahe":
        tiles = max(1, round(max(size) / CLAHE_TILE_PX))
        grey8 = cv2.createCLAHE(CLAHE_CLIP, (tiles, tiles)).apply(grey8)
    return grey8, resize_transform((width, height), size)


def detect_features(
    detector,
    grey: np.ndarray,
    to_work: np.ndarray,
    max_features: int | None,
    keep_image: bool = False,
    pyramid_scale: float | None = None,
) -> Features:
    """Detect and describe; keep the ``max_features`` strongest; map positions to full res.

    ``pyramid_scale``: for detectors that report a level-``L`` keypoint at ``u * scale**L``
    (ORB), the half-pixel shift of the pixel-centre convention, ``0.5 * (scale**L - 1)``, is
    added back; left alone it biases coarse-level points towards the top-left.
    """
    keypoints, descriptors = detector.detectAndCompute(grey, None)
    n = len(keypoints)
    pts = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(n, 2)
    resp = np.array([kp.response for kp in keypoints], dtype=np.float64)
    if pyramid_scale is not None and n:
        level = np.array([kp.octave for kp in keypoints], dtype=np.float64)
        pts += 0.5 * (pyramid_scale**level - 1.0)[:, None]
    if max_features is not None and n > max_features:
        keep = np.sort(np.argsort(-resp, kind="stable")[:max_features])
        pts, resp, descriptors = pts[keep], resp[keep], descriptors[keep]
    full = project_points(np.linalg.inv(to_work), pts) if len(pts) else pts
    return Features(full, pts, descriptors, resp, grey if keep_image else None)


def find_features(
    detector,
    image: np.ndarray,
    working_size: int | None,
    contrast: str,
    max_features: int | None,
    stretch_below: int = 500,
    keep_image: bool = False,
    pyramid_scale: float | None = None,
) -> tuple[Features, tuple[int, int], bool]:
    """Features of one frame: ``(features, working (width, height), stretched)``.

    ``contrast``: ``none``, ``stretch`` or ``clahe`` (see :func:`working_grey`), or ``auto``: as
    is, and again stretched if that found fewer than ``stretch_below`` features. Stretching every
    image would multiply the features (and the time) on an already contrasty wood grain; not
    stretching leaves a dim concrete with a handful.
    """
    first = contrast if contrast in ("stretch", "clahe") else "none"
    grey, to_work = working_grey(image, working_size, first)
    features = detect_features(detector, grey, to_work, max_features, keep_image, pyramid_scale)
    stretched = first != "none"
    if contrast == "auto" and len(features) < stretch_below:
        grey, to_work = working_grey(image, working_size, "stretch")
        features = detect_features(detector, grey, to_work, max_features, keep_image, pyramid_scale)
        stretched = True
    return features, (grey.shape[1], grey.shape[0]), stretched


class DescriptorIndex:
    """The reference descriptors, indexed once and queried for each frame's two nearest
    neighbours. ``flann``: FLANN kd-trees (float) or LSH (binary) through ``cv2.flann_Index``,
    whose answers come back as arrays; ``brute_force``: ``cv2.BFMatcher`` (L2 or Hamming).

    FLANN's random tree splits draw from OpenCV's RNG, which is seeded here, so the index (and
    every answer) is the same on every run.
    """

    def __init__(
        self,
        descriptors: np.ndarray,
        binary: bool,
        method: str = "flann",
        seed: int = 0,
        checks: int = 32,
    ):
        self.binary = binary
        self.method = method
        self.checks = checks
        self.train = descriptors if binary else np.asarray(descriptors, dtype=np.float32)
        cv2.setRNGSeed(int(seed))
        if method == "flann":
            params = (
                dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1)
                if binary
                else dict(algorithm=1, trees=4)
            )
            self.index = cv2.flann_Index(self.train, params)
        else:
            self.index = cv2.BFMatcher(cv2.NORM_HAMMING if binary else cv2.NORM_L2)

    def knn2(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, distances), each (N, 2); index -1 where no neighbour was found."""
        query = query if self.binary else np.asarray(query, dtype=np.float32)
        n = len(query)
        if self.method == "flann":
            idx, dist = self.index.knnSearch(query, 2, params=dict(checks=self.checks))
            idx = np.asarray(idx, np.int64).reshape(n, 2)
            dist = np.asarray(dist, np.float64).reshape(n, 2)
            if not self.binary:
                dist = np.sqrt(np.maximum(dist, 0.0))  # kd-tree answers squared L2
            return idx, dist
        idx = np.full((n, 2), -1, np.int64)
        dist = np.full((n, 2), np.inf)
        for row, pair in enumerate(self.index.knnMatch(query, self.train, k=2)):
            for k, m in enumerate(pair[:2]):
                idx[row, k] = m.trainIdx
                dist[row, k] = m.distance
        return idx, dist


def ratio_matches(
    index: DescriptorIndex, descriptors: np.ndarray | None, ratio: float
) -> np.ndarray:
    """(M, 3) array of (frame index, reference index, distance) passing Lowe's ratio test, one
    match per reference feature (its closest), sorted by distance (best first; USAC_PROSAC
    relies on that order)."""
    if descriptors is None or len(descriptors) == 0 or len(index.train) < 2:
        return np.zeros((0, 3))
    idx, dist = index.knn2(descriptors)
    good = (idx[:, 0] >= 0) & (idx[:, 1] >= 0) & (dist[:, 0] < ratio * dist[:, 1])
    rows = np.column_stack([np.nonzero(good)[0], idx[good, 0], dist[good, 0]]).astype(np.float64)
    if len(rows) == 0:
        return np.zeros((0, 3))
    rows = rows[np.lexsort((rows[:, 0], rows[:, 2]))]
    _, first = np.unique(rows[:, 1], return_index=True)
    return rows[np.sort(first)]


def align_to_reference(
    frame: Features,
    reference: Features,
    index: DescriptorIndex,
    config: MatchConfig,
    width: int,
    height: int,
) -> FrameAlignment:
    """Reference function: the homography frame -> reference from precomputed features.

    ``index`` is the :class:`DescriptorIndex` of the reference descriptors; ``width`` and
    ``height`` the frame size. Returns a :class:`FrameAlignment` whose ``reason`` says why the
    frame is unusable, or None. Homographies come back normalised (``H[2, 2] = 1``).
    """
    need = config.min_inliers
    info: dict = {"n_features": len(frame), "n_reference_features": len(reference)}
    if len(frame) < need:
        return FrameAlignment(
            None, f"too few features: {len(frame)} (need {need}, min_inliers)", info
        )
    matches = ratio_matches(index, frame.descriptors, config.ratio)
    info["n_matches"] = len(matches)
    floor = min(need, config.rematch_from) if config.rematch else need
    if len(matches) < max(floor, 4):
        return FrameAlignment(
            None,
            f"too few matches: {len(matches)} of {len(frame)} features "
            f"pass the ratio test {config.ratio:g} (need {floor}, "
            f"{'rematch_from' if floor < need else 'min_inliers'})",
            info,
        )
    qi = matches[:, 0].astype(np.int64)
    ti = matches[:, 1].astype(np.int64)
    src = frame.points[qi].astype(np.float32)
    dst = reference.points[ti].astype(np.float32)
    H, inl = _robust_homography(src, dst, config)
    if H is None:
        return FrameAlignment(None, f"no homography found by {config.estimator}", info)
    n_inliers = int(inl.sum())
    if config.rematch and config.rematch_from <= n_inliers < need:
        H, inl, matches = rematch(frame, reference, H, inl, matches, config, width, height)
        n_inliers = int(inl.sum())
        qi = matches[:, 0].astype(np.int64)
        ti = matches[:, 1].astype(np.int64)
        src = frame.points[qi].astype(np.float32)
        dst = reference.points[ti].astype(np.float32)
        info["n_guided_matches"] = len(matches)
        need = max(need, config.rematch_min_inliers)
    residual = np.linalg.norm(project_points(H, src[inl]) - dst[inl], axis=1)
    info.update(
        n_inliers=n_inliers,
        inlier_ratio=round(n_inliers / len(matches), 4),
        inlier_rmse_px=round(float(np.sqrt(np.mean(residual**2))), 4) if n_inliers else None,
    )
    inliers = np.column_stack([qi[inl], ti[inl]])
    if n_inliers < need:
        which = "rematch_min_inliers" if "n_guided_matches" in info else "min_inliers"
        return FrameAlignment(
            H,
            f"too few inliers: {n_inliers} of {len(matches)} matches within "
            f"{config.ransac_threshold:g} px (need {need}, {which})",
            info,
            inliers,
        )
    defect = homography_defect(H, width, height, points=src[inl], max_scale=config.max_scale)
    if defect is not None:
        return FrameAlignment(H, f"degenerate homography: {defect}", info, inliers)
    return FrameAlignment(H, None, info, inliers)


def _robust_homography(
    src: np.ndarray, dst: np.ndarray, config: MatchConfig
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``cv2.findHomography`` with the configured estimator, OpenCV's RNG seeded first:
    ``(H normalised to H[2, 2] = 1, bool inlier mask)`` or ``(None, None)``."""
    cv2.setRNGSeed(int(config.seed))
    H, mask = cv2.findHomography(
        np.asarray(src, np.float32),
        np.asarray(dst, np.float32),
        ESTIMATORS[config.estimator],
        config.ransac_threshold,
        maxIters=config.max_iters,
        confidence=config.confidence,
    )
    if H is None or mask is None:
        return None, None
    H = np.asarray(H, dtype=np.float64)
    if abs(H[2, 2]) > 1e-12:
        H = H / H[2, 2]
    return H, mask.ravel().astype(bool)


def rematch(
    frame: Features,
    reference: Features,
    H: np.ndarray,
    inliers: np.ndarray,
    matches: np.ndarray,
    config: MatchConfig,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Guided matching (Hartley & Zisserman, 4.8): grow a first homography's support.

    Used for frames whose first fit has at least ``rematch_from`` but fewer than
    ``min_inliers`` inliers; frames that pass keep the plain result (on small, sharp frames the
    extra, less distinctive guided matches cost precision).

    A feature-poor or repetitive frame gives a first RANSAC fit to a handful of distinctive
    matches, often clustered, so the homography is loose away from them. Matching again near
    where ``H`` sends every feature (:func:`guided_matches`, radius ``rematch_radius`` of the
    image diagonal, then twice the RANSAC threshold) finds the many features the global ratio
    test threw away as ambiguous; RANSAC refits on them, and a final least-squares fit to all
    guided matches within the threshold, repeated until that set is stable, removes the bias of
    RANSAC's minimal sample.

    A wrong first homography predicts unrelated places, where hardly any descriptor is close
    enough (``max_distance``: 1.25 x the largest descriptor distance among the first inliers),
    so its support does not grow and ``min_inliers`` still rejects it. A refit with less
    support than the previous one is not taken. Returns ``(H, inlier mask, matches)``.
    """
    max_distance = float(matches[inliers, 2].max()) * 1.25
    n_inliers = int(inliers.sum())
    for radius in (
        config.rematch_radius * float(np.hypot(width, height)),
        2.0 * config.ransac_threshold,
    ):
        rows = guided_matches(frame, reference, H, radius, config.ratio, max_distance)
        if len(rows) < max(n_inliers, 4):
            break
        H_g, inl_g = _robust_homography(
            frame.points[rows[:, 0].astype(np.int64)],
            reference.points[rows[:, 1].astype(np.int64)],
            config,
        )
        if H_g is None or int(inl_g.sum()) < n_inliers:
            break
        H, inliers, matches, n_inliers = H_g, inl_g, rows, int(inl_g.sum())
    src = frame.points[matches[:, 0].astype(np.int64)]
    dst = reference.points[matches[:, 1].astype(np.int64)]
    for _ in range(10):
        H_ls, _ = cv2.findHomography(src[inliers], dst[inliers], 0)
        if H_ls is None or abs(H_ls[2, 2]) < 1e-12:
            break
        H_ls = H_ls / H_ls[2, 2]
        inl_ls = np.linalg.norm(project_points(H_ls, src) - dst, axis=1) < config.ransac_threshold
        if int(inl_ls.sum()) < n_inliers:
            break
        stable = np.array_equal(inl_ls, inliers)
        H, inliers, n_inliers = H_ls, inl_ls, int(inl_ls.sum())
        if stable:
            break
    return H, inliers, matches


def pairs_within(query: np.ndarray, points: np.ndarray, radius: float):
    """``(query index, point index)`` of every pair of a ``query`` (Q, 2) and a ``points``
    (P, 2) row at most ``radius`` apart, by query index (within one query by point index).

    The points are bucketed on a grid of ``radius`` cells and each query compares only the
    3 x 3 cells round its own, so it costs about the number of pairs close enough, not Q x P;
    what ``scipy.spatial.cKDTree.query_ball_point`` gives, without loading scipy.spatial
    (0.2-0.3 s, more than the matching)."""
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(query) == 0 or len(points) == 0 or not radius > 0:
        return empty
    origin = np.minimum(query.min(axis=0), points.min(axis=0))
    cell_p = np.floor((points - origin) / radius).astype(np.int64)
    cell_q = np.floor((query - origin) / radius).astype(np.int64)
    stride = int(max(cell_p[:, 1].max(), cell_q[:, 1].max())) + 3  # a column of cells, padded
    key_p = cell_p[:, 0] * stride + cell_p[:, 1]
    order = np.argsort(key_p, kind="stable")
    sorted_keys = key_p[order]
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            key = (cell_q[:, 0] + dx) * stride + (cell_q[:, 1] + dy)
            lo = np.searchsorted(sorted_keys, key, "left")
            hi = np.searchsorted(sorted_keys, key, "right")
            counts = hi - lo
            if not counts.any():
                continue
            q = np.repeat(np.arange(len(query)), counts)
            starts = np.repeat(lo - np.cumsum(counts) + counts, counts)
            rows.append(q)
            cols.append(order[np.arange(len(q)) + starts])
    if not rows:
        return empty
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    gap = query[rows] - points[cols]
    close = np.einsum("ij,ij->i", gap, gap) <= radius * radius
    rows, cols = rows[close], cols[close]
    by_query = np.lexsort((cols, rows))
    return rows[by_query], cols[by_query]


def guided_matches(
    frame: Features,
    reference: Features,
    H: np.ndarray,
    radius: float,
    ratio: float,
    max_distance: float,
) -> np.ndarray:
    """Matches found again with a homography's help (guided matching): ``(M, 3)`` rows of
    (frame index, reference index, distance) as :func:`ratio_matches` returns them.

    Each frame feature is compared only with the reference features within ``radius``
    (full-resolution pixels) of where ``H`` sends it. On a repetitive texture (tiles, grout
    crossings) Lowe's ratio test against the *whole* reference rejects every match, since each
    crossing has look-alikes one period away; against the few features near the predicted
    position it is decisive again. The nearest must still pass the ratio test against the
    second nearest in the neighbourhood, if there is one, and lie within ``max_distance``
    (the caller passes a margin over its RANSAC inliers' distances), so an unrelated feature
    that merely happens to be close is not taken. One match per reference feature (its closest).
    """
    if frame.descriptors is None or len(frame) == 0 or len(reference) == 0:
        return np.zeros((0, 3))
    pred = project_points(H, frame.points)
    finite = np.nonzero(np.all(np.isfinite(pred), axis=1))[0]
    rows, cols = pairs_within(pred[finite], np.asarray(reference.points, np.float64), radius)
    if len(rows) == 0:
        return np.zeros((0, 3))
    rows = finite[rows]
    fd = np.asarray(frame.descriptors, np.float32)
    rd = np.asarray(reference.descriptors, np.float32)
    dist = np.empty(len(rows), np.float64)
    for start in range(0, len(rows), 8192):
        sl = slice(start, start + 8192)
        dist[sl] = np.linalg.norm(fd[rows[sl]] - rd[cols[sl]], axis=1)
    order = np.lexsort((cols, dist, rows))
    rows, cols, dist = rows[order], cols[order], dist[order]
    best = np.nonzero(np.r_[True, rows[1:] != rows[:-1]])[0]
    runner_up = np.minimum(best + 1, len(rows) - 1)
    second = np.where(rows[runner_up] == rows[best], dist[runner_up], np.inf)
    second[runner_up == best] = np.inf
    keep = (dist[best] <= max_distance) & (dist[best] < ratio * second)
    out = np.column_stack([rows[best][keep], cols[best][keep], dist[best][keep]]).astype(np.float64)
    if len(out) == 0:
        return np.zeros((0, 3))
    out = out[np.lexsort((out[:, 0], out[:, 2]))]
    _, first_ref = np.unique(out[:, 1], return_index=True)
    return out[np.sort(first_ref)]


def _draw_matches(
    frame: Features, reference: Features, inliers: np.ndarray, frame_index: int, limit: int = 300
) -> np.ndarray:
    """The paper's Figure 3: inlier matches of one frame (left) against the reference (right)."""
    if len(inliers) > limit:
        inliers = inliers[np.linspace(0, len(inliers) - 1, limit).astype(int)]
    kp_f = [cv2.KeyPoint(float(x), float(y), 4) for x, y in frame.points_work]
    kp_r = [cv2.KeyPoint(float(x), float(y), 4) for x, y in reference.points_work]
    dm = [cv2.DMatch(int(q), int(t), 0.0) for q, t in inliers]
    left = cv2.cvtColor(frame.work_image, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(reference.work_image, cv2.COLOR_GRAY2BGR)
    picture = cv2.drawMatches(
        left, kp_f, right, kp_r, dm, None, matchColor=(0, 255, 0), singlePointColor=(0, 0, 255)
    )
    cv2.putText(
        picture,
        f"frame {frame_index}: {len(dm)} inliers shown",
        (10, 30),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.8,
        (0, 255, 255),
        2,
    )
    return picture
