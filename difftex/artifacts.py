"""The typed values that stages hand to each other.

Each artifact can turn itself into a JSON-able ``meta`` dict plus named numpy arrays and back
(:meth:`Artifact.to_state` / :meth:`Artifact.from_state`). That is what the stage cache stores:
JSON and ``.npz`` with ``allow_pickle=False``, never pickle, so a cache entry can be checked and
cannot execute code.

Images everywhere are float32 arrays, H x W x 3, channel order BGR (OpenCV's), holding the
*encoded* pixel values of the frames scaled to [0, 1] (an 8-bit 255 is 1.0). Masks are bool H x W.
Homographies are float64 3 x 3 mapping frame pixels to reference pixels (OpenCV coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


class Artifact:
    """Base class: subclasses are dataclasses and implement to_state / from_state."""

    kind: ClassVar[str] = "artifact"

    def to_state(self) -> tuple[dict, dict[str, np.ndarray]]:
        raise NotImplementedError

    @classmethod
    def from_state(cls, meta: dict, arrays: dict[str, np.ndarray]) -> Artifact:
        raise NotImplementedError


def _int_keys(d: dict) -> dict:
    return {int(k): v for k, v in d.items()}


@dataclass
class Selection(Artifact):
    """Frame indices chosen for alignment (the reference included), in a stable order."""

    kind: ClassVar[str] = "selection"
    indices: list[int]
    info: dict = field(default_factory=dict)  # JSON-able notes (directions, fallback used, ...)

    def to_state(self):
        return {"indices": [int(i) for i in self.indices], "info": self.info}, {}

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(indices=list(meta["indices"]), info=meta.get("info", {}))


#: ``Alignment.info[i]["support"]`` of a homography only the orientation prior vouches for
PRIOR_ONLY = "orientation prior only"


@dataclass
class Alignment(Artifact):
    """Per-frame homographies (frame -> reference); ``dropped`` gives each failed frame's reason.

    ``homographies`` holds every homography that was estimated, including those of frames that
    were then dropped (e.g. degenerate), as DESIGN.md section 3 asks. ``info`` holds JSON-able
    per-frame details (matches, inliers, residual). ``inliers`` (optional) holds, per frame,
    the feature matches its homography was fitted to as float32 (K, 4) rows (frame x, y,
    reference x, y): a later refinement checks that it stays consistent with them.
    ``info[i]["support"] == PRIOR_ONLY`` marks a homography that no feature match supports
    (an orientation prior and an image correlation found it): a refinement that cannot
    converge on it has nothing else to fall back on and drops the frame.
    """

    kind: ClassVar[str] = "alignment"
    homographies: dict[int, np.ndarray]
    dropped: dict[int, str] = field(default_factory=dict)
    info: dict[int, dict] = field(default_factory=dict)
    inliers: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def aligned(self) -> list[int]:
        """Frames with a usable homography, sorted."""
        return sorted(i for i in self.homographies if i not in self.dropped)

    def to_state(self):
        keys = sorted(self.homographies)
        stack = np.array([self.homographies[k] for k in keys], dtype=np.float64).reshape(-1, 3, 3)
        meta = {
            "keys": keys,
            "dropped": {str(k): v for k, v in self.dropped.items()},
            "info": {str(k): v for k, v in self.info.items()},
        }
        arrays = {"homographies": stack}
        if self.inliers:  # only when carried: an alignment without them keeps its old state
            order = sorted(self.inliers)
            meta["inlier_keys"] = [int(k) for k in order]  # lists: JSON may reorder a dict
            meta["inlier_counts"] = [int(len(self.inliers[k])) for k in order]
            arrays["inlier_points"] = np.concatenate(
                [np.asarray(self.inliers[k], np.float32).reshape(-1, 4) for k in order]
            )
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        stack = arrays["homographies"]
        inliers, start = {}, 0
        for k, n in zip(meta.get("inlier_keys", []), meta.get("inlier_counts", [])):
            inliers[int(k)] = np.asarray(arrays["inlier_points"][start : start + n], np.float32)
            start += n
        return cls(
            homographies={int(k): stack[i] for i, k in enumerate(meta["keys"])},
            dropped=_int_keys(meta["dropped"]),
            info=_int_keys(meta["info"]),
            inliers=inliers,
        )


@dataclass
class Scores(Artifact):
    """Per-frame alignment quality and the frames kept for compositing (reference included)."""

    kind: ClassVar[str] = "scores"
    ncc: dict[int, float]
    kept: list[int]
    dropped: dict[int, str] = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def to_state(self):
        return {
            "ncc": {str(k): float(v) for k, v in self.ncc.items()},
            "kept": [int(i) for i in self.kept],
            "dropped": {str(k): v for k, v in self.dropped.items()},
            "info": self.info,
        }, {}

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(
            ncc=_int_keys(meta["ncc"]),
            kept=list(meta["kept"]),
            dropped=_int_keys(meta["dropped"]),
            info=meta.get("info", {}),
        )


@dataclass
class Image(Artifact):
    """An image (BGR float32 in [0, 1]) with an optional bool mask of pixels that hold data."""

    kind: ClassVar[str] = "image"
    pixels: np.ndarray
    valid: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def to_state(self):
        arrays = {"pixels": np.ascontiguousarray(self.pixels, dtype=np.float32)}
        if self.valid is not None:
            arrays["valid"] = np.ascontiguousarray(self.valid, dtype=bool)
        return {"info": self.info}, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(pixels=arrays["pixels"], valid=arrays.get("valid"), info=meta.get("info", {}))


@dataclass
class Mask(Artifact):
    """A bool H x W mask of the material sample (True) against the background (False)."""

    kind: ClassVar[str] = "mask"
    mask: np.ndarray
    info: dict = field(default_factory=dict)

    def to_state(self):
        return {"info": self.info}, {"mask": np.ascontiguousarray(self.mask, dtype=bool)}

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(mask=arrays["mask"], info=meta.get("info", {}))


@dataclass
class Quad(Artifact):
    """The fitted rectangle as four reference-image points, in the texture's corner order
    (0,0), (W,0), (W,H), (0,H); ``aspect`` is its metric width / height on the surface."""

    kind: ClassVar[str] = "quad"
    corners: np.ndarray  # (4, 2) float64
    aspect: float
    info: dict = field(default_factory=dict)

    def to_state(self):
        return {"aspect": float(self.aspect), "info": self.info}, {
            "corners": np.asarray(self.corners, dtype=np.float64).reshape(4, 2)
        }

    @classmethod
    def from_state(cls, meta, arrays):
        return cls(corners=arrays["corners"], aspect=meta["aspect"], info=meta.get("info", {}))


ARTIFACT_TYPES: dict[str, type[Artifact]] = {
    cls.kind: cls for cls in (Selection, Alignment, Scores, Image, Mask, Quad)
}


def register_artifact_type(cls: type[Artifact]) -> type[Artifact]:
    """Make a new artifact type known to the cache (for third-party stage kinds)."""
    existing = ARTIFACT_TYPES.get(cls.kind)
    if existing is not None and existing is not cls:
        raise ValueError(f"artifact kind {cls.kind!r} already registered by {existing!r}")
    ARTIFACT_TYPES[cls.kind] = cls
    return cls


def jsonable(value: Any) -> Any:
    """Turn numpy scalars/arrays inside ``value`` into plain JSON types."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
