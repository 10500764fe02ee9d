"""The parameters every feature matcher stage shares (:mod:`.matcher`): detection size, ratio
test, robust estimator, the flow polish and their bounds, declared once for SIFT, ORB and AKAZE.
"""

from __future__ import annotations

from difftex.params import Param

from .features import ESTIMATORS

#: most features a frame keeps (``max_features``; ORB's "all"): brute-force matching is
#: quadratic in it, and the feature counts (``min_inliers``, ...) mean nothing beyond it
MAX_FEATURES = 100_000
#: largest ``max_scale``: an area ratio of 10^4 between a frame and the reference is no
#: plausible view of the same plane (and ``max_scale ** 2`` must stay a float)
MAX_SCALE = 100.0


def common_params(
    working_size: int,
    ratio: float,
    max_features: int,
    matcher: str,
    estimator: str = "ransac",
    polish: str = "flow",
):
    return (
        Param(
            "working_size",
            "int",
            working_size,
            "long side in pixels of the image features are found on (null: full resolution)",
            minimum=64,
            maximum=65536,
            nullable=True,
        ),
        Param(
            "max_downscale",
            "float",
            4.0,
            "find features at no less than the frame's long side / max_downscale, whatever "
            "working_size says (large frames)",
            minimum=1.0,
            maximum=64.0,
        ),
        Param(
            "max_features",
            "int",
            max_features,
            "keep at most this many strongest features per frame (null: all)",
            minimum=4,
            maximum=MAX_FEATURES,
            nullable=True,
        ),
        Param(
            "ratio",
            "float",
            ratio,
            "Lowe's ratio test: best / second-best distance below this",
            minimum=0.1,
            maximum=1.0,
        ),
        Param(
            "matcher",
            "str",
            matcher,
            "descriptor search: flann (kd-tree / LSH) or brute_force",
            choices=("flann", "brute_force"),
        ),
        Param(
            "flann_checks",
            "int",
            32,
            "FLANN leaves searched per query (more: slower, exact)",
            minimum=1,
            maximum=100_000,
        ),
        Param(
            "estimator",
            "str",
            estimator,
            "robust homography estimator (ransac as in the paper, or OpenCV USAC variants)",
            choices=tuple(ESTIMATORS),
        ),
        Param(
            "ransac_threshold",
            "float",
            3.0,
            "inlier reprojection threshold in full-resolution pixels",
            minimum=0.1,
            maximum=100.0,
        ),
        Param(
            "min_inliers",
            "int",
            15,
            "frames with fewer inliers are dropped",
            minimum=4,
            maximum=MAX_FEATURES,
        ),
        Param(
            "rematch",
            "bool",
            True,
            "guided matching for frames short of min_inliers: match again near where the first "
            "homography sends each feature (ratio test among neighbours) and refit; recovers "
            "feature-poor and repetitive frames",
        ),
        Param(
            "rematch_radius",
            "float",
            0.01,
            "first guided-matching search radius, a fraction of the image diagonal",
            minimum=0.0,
            maximum=0.2,
        ),
        Param(
            "rematch_from",
            "int",
            6,
            "guided matching starts from a first homography with at least this many inliers "
            "(the result must still reach min_inliers)",
            minimum=4,
            maximum=MAX_FEATURES,
        ),
        Param(
            "rematch_min_inliers",
            "int",
            30,
            "inliers a guided re-match must reach (its matches are less distinctive than the "
            "ratio test's: on a small repetitive frame a low count can lock one period off)",
            minimum=4,
            maximum=MAX_FEATURES,
        ),
        Param(
            "max_iters",
            "int",
            2000,
            "maximum robust-estimator iterations",
            minimum=10,
            maximum=100_000,
        ),
        Param(
            "confidence",
            "float",
            0.995,
            "robust-estimator confidence",
            minimum=0.5,
            maximum=0.999999,
        ),
        Param(
            "max_scale",
            "float",
            8.0,
            "drop homographies that scale areas (at the inliers) beyond max_scale^2 or below "
            "its inverse",
            minimum=1.0,
            maximum=MAX_SCALE,
        ),
        Param(
            "contrast",
            "str",
            "auto",
            "grey normalisation before detection: stretch (1st..99th percentile to full "
            "range), none, auto (stretch frames that have fewer than stretch_below "
            "features as they are) or clahe (local contrast equalisation: a faint texture "
            "beside a glint or a bright background; amplifies noise)",
            choices=("auto", "stretch", "none", "clahe"),
        ),
        Param(
            "stretch_below",
            "int",
            100,
            "feature count below which auto stretches",
            minimum=0,
            maximum=MAX_FEATURES,
        ),
        Param(
            "polish",
            "str",
            polish,
            "sub-pixel polish of each homography at full resolution: flow (Lucas-Kanade "
            "tracks of the reference's corners into the warped frame, RANSAC refit; a few ms "
            "a frame, lets a small working_size reach full-resolution precision) or none",
            choices=("none", "flow"),
        ),
        Param(
            "flow_window",
            "int",
            25,
            "Lucas-Kanade window side in pixels (polish: flow)",
            minimum=5,
            maximum=101,
        ),
        Param(
            "flow_levels",
            "int",
            None,
            "Lucas-Kanade pyramid levels above the flow's resolution (polish: flow; null: one "
            "per halving from there to the working resolution, at least one)",
            minimum=0,
            maximum=8,
            nullable=True,
        ),
        Param(
            "flow_size",
            "int",
            2048,
            "long side of the images the flow runs on (polish: flow; larger frames are "
            "downscaled: their pixels are softer than a 25 px window needs; null: full)",
            minimum=64,
            maximum=65536,
            nullable=True,
        ),
        Param(
            "flow_max_shift_px",
            "float",
            3.0,
            "a polish that moves the feature inliers further than this many working-"
            "resolution pixels is refused (polish: flow)",
            minimum=0.1,
            maximum=100.0,
        ),
        Param(
            "threads",
            "int",
            None,
            "frames matched at once (null: one per CPU core); results do not depend on it",
            minimum=1,
            maximum=256,
            nullable=True,
        ),
    )


#: the values of the SIFT matchers' ``affine`` param
AFFINE_MODES = ("off", "fallback", "always")


def affine_params():
    """The affine-invariant (ASIFT) matching params of ``matcher.sift`` and ``matcher.guided``
    (:mod:`.matcher`, :class:`.matcher.AffineFeatures`)."""
    return (
        Param(
            "affine",
            "str",
            "off",
            "affine-invariant matching for grazing views (ASIFT: SIFT on simulated tilts of "
            "both images): off, fallback (frames whose plain SIFT fit fails, has fewer than "
            "affine_below inliers or disagrees with the orientation prior, and whose "
            "orientation, if known, is at least affine_min_obliquity_deg from the normal) or "
            "always (every frame); the fit with more inliers is kept",
            choices=AFFINE_MODES,
        ),
        Param(
            "affine_working_size",
            "int",
            800,
            "long side of the images the affine features are found on (affine)",
            minimum=64,
            maximum=65536,
        ),
        Param(
            "affine_max_tilt",
            "int",
            3,
            "simulated tilts sqrt(2)^k for k below this (3: 1, 1.41, 2; each tilt adds "
            "views turned in steps of 72 / tilt degrees; affine)",
            minimum=1,
            maximum=6,
        ),
        Param(
            "affine_max_features",
            "int",
            8000,
            "keep at most this many strongest affine features per image (affine)",
            minimum=4,
            maximum=MAX_FEATURES,
        ),
        Param(
            "affine_below",
            "int",
            50,
            "affine: fallback also tries frames whose plain fit has fewer inliers than this",
            minimum=0,
            maximum=MAX_FEATURES,
        ),
        Param(
            "affine_min_obliquity_deg",
            "float",
            40.0,
            "affine: fallback tries only frames whose orientation puts the optical axis at "
            "least this far from the plane's normal (frames without one: any)",
            minimum=0.0,
            maximum=90.0,
        ),
    )
