"""Capture directories, version 1 (docs/DESIGN.md section 2).

:func:`open_capture` reads ``capture.yaml``, checks every path and quaternion, decodes the
reference frame, and parses ``ground_truth/truth.yaml`` when present. Other frames are checked
cheaply here (exists, not truncated) and decoded on use; a frame that fails is reported through
:meth:`Capture.try_load` so stages drop it with its reason instead of crashing.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from .artifacts import Artifact
from .errors import CaptureError, FrameError
from .imageio import (
    DEFAULT_PIXEL_BUDGET,
    IMAGE_SUFFIXES,
    check_frame_file,
    configured_pixel_budget,
    read_image,
    read_preview,
    to_float,
)
from .yamlio import Node, _short_number, load_yaml

CAPTURE_FILE = "capture.yaml"
TRUTH_FILE = "ground_truth/truth.yaml"
FRAME_CACHE_ENV = "DIFFTEX_FRAME_CACHE_MB"
#: default frame cache: 32 frames of 960x720 (8-bit), four of 5 MP; memory stays bounded
#: however many frames there are (at 5 MP a larger cache bought two hits a run, at 15 MB each)
DEFAULT_FRAME_CACHE_MB = 64
#: long side of the grey thumbnails kept per frame (:meth:`Capture.grey_thumbnail`): the
#: scorer's working size, so scoring reads them instead of decoding every frame again
THUMBNAIL_LONG_SIDE = 640
#: long side of the colour previews kept per decoded frame (:meth:`Capture.try_preview`):
#: report.html shows every frame, and decoding them all again cost more than the pipeline
PREVIEW_LONG_SIDE = 320
#: the largest frame cache accepted (1 TiB): a larger figure is a typo
FRAME_CACHE_MAX_MB = 2**20
#: the largest image side a capture's camera block may give (the pixel budget bounds the area)
MAX_SIDE = 2**20
#: focal lengths within these multiples of the image's longer side (a 0.06 to 179.9 degree
#: field of view); principal points within this many image sizes of the image
FOCAL_RANGE = (1e-3, 1e3)
PRINCIPAL_RANGE = 2.0
#: the keys of ``metadata.sensor`` that difftex reads: (kind, minimum, maximum); noise figures
#: are in units of ``white_level`` (checked against it separately)
SENSOR_KEYS = {
    "read_noise": (float, 0.0, None),
    "shot_noise": (float, 0.0, None),
    "gain": (float, 0.0, None),
    "white_level": (float, 1e-3, 2.0**32),
    "black_level": (float, 0.0, 2.0**32),
    "bit_depth": (int, 1, 32),
    "exposure": (float, 1e-12, 1e12),
    "vignetting": (float, 0.0, 0.99),
    "exposure_jitter": (float, 0.0, 5.0),
    "white_balance_jitter": (float, 0.0, 5.0),
    "jpeg_quality": ((int, type(None)), 1, 100),
    "tone_curve": (str, None, None),
    "model": (str, None, None),
    "noise_domain": (str, None, None),
}
TONE_CURVES = ("srgb", "linear")
QUATERNION_LIMIT = 1e6
#: horizontal field of view assumed when a capture gives no intrinsics (a typical phone
#: main camera is 64-70 degrees wide in 4:3)
DEFAULT_HFOV_DEG = 66.0


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def default(cls, width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> Camera:
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)


@dataclass
class Frame:
    index: int
    image: str  # as written in capture.yaml
    path: Path  # resolved
    time: float | None = None
    orientation: np.ndarray | None = None  # unit quaternion [w, x, y, z], device -> world


@dataclass
class Truth:
    """Parsed ``ground_truth/truth.yaml`` (all fields optional)."""

    root: Path
    raw: dict
    material_corners: np.ndarray | None = None
    homographies: list = field(default_factory=list)  # per frame: 3x3 or None
    orientations_true: list = field(default_factory=list)  # per frame: [w,x,y,z] or None

    def image_path(self, key: str) -> Path | None:
        """The file named at ``key``, if it is a name inside the capture directory."""
        name = self.raw.get(key)
        if (
            not isinstance(name, str)
            or not name
            or _bad_file_name(name)
            or Path(name).is_absolute()
        ):
            return None
        return _inside(self.root.parent, str(Path(self.root.name) / name))  # in the capture

    def load(self, key: str) -> np.ndarray | None:
        """``diffuse_reference``, ``diffuse_texture`` or ``albedo`` as float BGR [0, 1]."""
        path = self.image_path(key)
        if path is None or not path.is_file():
            return None
        return to_float(_three_channels(read_image(path), path))

    def load_stored(self, key: str) -> np.ndarray | None:
        """As :meth:`load`, with the pixels as stored (uint8, uint16 or float): what the
        metrics read (a quarter of the float image's memory, and 8-bit levels exactly)."""
        path = self.image_path(key)
        if path is None or not path.is_file():
            return None
        return _three_channels(read_image(path), path)


def _three_channels(image: np.ndarray, path: Path) -> np.ndarray:
    if image.ndim == 2:
        raise FrameError(
            "grey (single-channel) image; difftex needs colour frames",
            path,
            fix="export the frame in colour",
        )
    if image.shape[2] == 4:
        raise FrameError("image has an alpha channel", path, fix="export it without alpha")
    if image.shape[2] != 3:
        raise FrameError(f"image has {image.shape[2]} channels", path, fix="export it as RGB")
    return image


@dataclass
class Capture(Artifact):
    """A loaded capture. Images come from :meth:`load` as float32 BGR in [0, 1]."""

    kind: ClassVar[str] = "capture"
    root: Path
    frames: list[Frame]
    reference: int
    camera: Camera | None
    width: int
    height: int
    dtype: np.dtype
    truth: Truth | None = None
    metadata: dict = field(default_factory=dict)
    unusable: dict[int, str] = field(default_factory=dict)  # known-bad frames and why
    _decoded: OrderedDict = field(default_factory=OrderedDict, repr=False, compare=False)
    _decoded_lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)
    _thumbs: dict = field(default_factory=dict, repr=False, compare=False)
    _previews: dict = field(default_factory=dict, repr=False, compare=False)
    pixel_budget: int = DEFAULT_PIXEL_BUDGET

    @property
    def yaml_path(self) -> Path:
        return self.root / CAPTURE_FILE

    @property
    def bit_depth(self) -> int:
        return {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(np.dtype(self.dtype), 32)

    @property
    def usable(self) -> list[int]:
        return [f.index for f in self.frames if f.index not in self.unusable]

    def intrinsics(self) -> Camera:
        """The capture's camera, or a default field of view (DEFAULT_HFOV_DEG) if absent."""
        return self.camera or Camera.default(self.width, self.height)

    def load_raw(self, index: int) -> np.ndarray:
        """The frame as stored; raises :class:`FrameError` if it cannot be used.

        Decoded frames are kept in a small cache (``DIFFTEX_FRAME_CACHE_MB``, default 64)
        because several stages read the same frames in turn; callers get their own copy. The
        cache keeps the first frames that fit and then stops taking new ones: the stages read
        the frames in the same order one after another, where least-recently-used eviction
        would evict each frame just before it is read again (no hit at all once the frames
        outgrow the cache). The reference, which every stage reads, is always kept."""
        image, shared = self._stored_and_shared(index)
        return image.copy() if shared else image

    def _stored(self, index: int) -> np.ndarray:
        """:meth:`load_raw` without the copy: the array may be the cache's own (read only)."""
        return self._stored_and_shared(index)[0]

    def _stored_and_shared(self, index: int) -> tuple[np.ndarray, bool]:
        frame = self.frames[index]
        if index in self.unusable:
            raise FrameError(self.unusable[index], frame.path)
        with self._decoded_lock:
            cached = self._decoded.get(index)
            if cached is not None:
                return cached, True
        image = self._decode(index)
        self._keep_preview(index, image)
        budget = _frame_cache_bytes()
        if image.nbytes > budget:
            return image, False
        with self._decoded_lock:  # stages may load frames from several threads
            if index in self._decoded:  # another thread decoded it meanwhile
                return self._decoded[index], True
            if index == self.reference:  # always kept: the latest others make room
                while self._cached_bytes() + image.nbytes > budget:
                    del self._decoded[next(reversed(self._decoded))]
            elif self._cached_bytes() + image.nbytes > budget:
                return image, False  # full: the frames cached first stay
            image.setflags(write=False)  # the cache's copy: callers of load_raw get their own
            self._decoded[index] = image
        return image, True

    def _cached_bytes(self) -> int:
        return sum(a.nbytes for a in self._decoded.values())

    def _decode(self, index: int) -> np.ndarray:
        frame = self.frames[index]
        image = _three_channels(read_image(frame.path, self.pixel_budget), frame.path)
        if image.shape[:2] != (self.height, self.width):
            raise FrameError(
                f"image is {image.shape[1]}x{image.shape[0]} but the reference is "
                f"{self.width}x{self.height}",
                frame.path,
                fix="use frames of one size",
            )
        if image.dtype != self.dtype:
            raise FrameError(
                f"image is {image.dtype} but the reference is {np.dtype(self.dtype)}",
                frame.path,
                fix="use one bit depth for all frames",
            )
        return image

    def load(self, index: int) -> np.ndarray:
        """The frame as float32 BGR in [0, 1]; raises :class:`FrameError`."""
        return to_float(self.load_raw(index))

    def forget_frames(self) -> None:
        """Empty the decoded-frame cache but for the reference: once the stages are done
        only the reference is read again (the metrics, the glare check), and the frames
        cached would be held through the metrics and the report for nothing."""
        with self._decoded_lock:
            for index in [i for i in self._decoded if i != self.reference]:
                del self._decoded[index]

    def load_grey(self, index: int) -> np.ndarray:
        """The frame as float32 grey in [0, 1], the same values as ``as_grey(load(index))``
        without the float colour frame (:func:`difftex.imaging.grey_of_stored`): the stages
        that read only grey (features, flow, ECC, scoring) take this; raises
        :class:`FrameError`."""
        from .imaging import grey_of_stored

        return grey_of_stored(self._stored(index))

    def try_load_grey(self, index: int) -> tuple[np.ndarray | None, str | None]:
        """(grey image, None), or (None, reason) after marking the frame unusable."""
        return self._try(self.load_grey, index)

    def _keep_preview(self, index: int, image: np.ndarray) -> None:
        if index in self._previews:
            return

        size = self.thumbnail_size(PREVIEW_LONG_SIDE)
        small = image if image.shape[1::-1] == size else _shrink_by_area(image, size)
        small = small.copy() if small is image else small
        small.setflags(write=False)
        self._previews[index] = small

    def try_preview(self, index: int) -> tuple[np.ndarray | None, str | None]:
        """(the frame as stored, reduced so its long side is at most PREVIEW_LONG_SIDE, None)
        or (None, reason), like :meth:`try_load`: kept from when the frame was decoded, else
        decoded now, a JPEG at a reduced scale (:func:`difftex.imageio.read_preview`: report.html
        shows every frame, most never decoded by the run), and not kept in the frame cache."""
        if index not in self._previews:
            try:
                if index in self.unusable:
                    raise FrameError(self.unusable[index], self.frames[index].path)
                size = (self.width, self.height)
                image = read_preview(
                    self.frames[index].path, PREVIEW_LONG_SIDE, size, self.pixel_budget
                )
                self._keep_preview(index, self._decode(index) if image is None else image)
            except FrameError as exc:
                self.unusable[index] = exc.message
                return None, exc.message
        return self._previews[index], None

    def thumbnail_size(self, long_side: int = THUMBNAIL_LONG_SIDE) -> tuple[int, int]:
        """(width, height) of a frame reduced so its long side is at most ``long_side``."""
        width, height = self.width, self.height
        if max(width, height) <= long_side:
            return width, height
        s = long_side / max(width, height)
        return max(1, round(width * s)), max(1, round(height * s))

    def grey_thumbnail(
        self, index: int, size: tuple[int, int], grey: np.ndarray | None = None
    ) -> np.ndarray:
        """Frame ``index`` as float32 grey reduced (``INTER_AREA``) to ``size`` (width, height),
        from its full-resolution grey ``grey`` if the caller has it (the matcher does), else
        loaded. Those of :meth:`thumbnail_size` are kept (a megabyte a frame), so a later stage
        gets the same array without decoding the frame again; raises :class:`FrameError`."""
        key = (index, tuple(size))
        cached = self._thumbs.get(key)
        if cached is not None:
            return cached
        import cv2

        if grey is None:
            grey = self.load_grey(index)
        small = (
            grey
            if grey.shape[1::-1] == tuple(size)
            else cv2.resize(grey, tuple(size), interpolation=cv2.INTER_AREA)
        )
        if tuple(size) == self.thumbnail_size():
            small = small.copy() if small is grey else small  # the caller's array stays its own
            small.setflags(write=False)  # shared between stages
            self._thumbs[key] = small
        return small

    def try_load(self, index: int) -> tuple[np.ndarray | None, str | None]:
        """(image, None), or (None, reason) after marking the frame unusable."""
        return self._try(self.load, index)

    def try_load_raw(self, index: int) -> tuple[np.ndarray | None, str | None]:
        """(the frame as stored, None), or (None, reason) after marking the frame unusable:
        :meth:`try_load` without the float conversion (a 5 MP frame's is 60 MB)."""
        return self._try(self.load_raw, index)

    def _try(self, load, index: int) -> tuple[np.ndarray | None, str | None]:
        try:
            return load(index), None
        except FrameError as exc:
            reason = exc.message
            self.unusable[index] = reason
            return None, reason

    def digest(self) -> str:
        """Content digest of capture.yaml, every frame file and the truth (for the cache)."""
        h = hashlib.sha256()
        h.update(self.yaml_path.read_bytes())
        for frame in self.frames:
            h.update(frame.image.encode("utf-8", "surrogateescape"))
            try:  # a FIFO or device would block or never end: only regular files are read
                if frame.index in self.unusable:  # not read again (it may be 2 GiB)
                    h.update(f"<unusable: {self.unusable[frame.index]}>".encode())
                    continue
                h.update(
                    hashlib.sha256(frame.path.read_bytes()).digest()
                    if frame.path.is_file()
                    else b"<missing>"
                )
            except OSError:
                h.update(b"<missing>")
        truth = self.root / TRUTH_FILE
        if truth.exists():
            h.update(truth.read_bytes())
        return h.hexdigest()

    def to_state(self):
        raise TypeError("a Capture is a source, not a cached artifact")


def _shrink_by_area(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` reduced to ``size`` (width, height) by area averaging, first by the largest
    whole factor (OpenCV's fast path for whole factors: at 5 MP to 320 px, 8 ms against 15 ms
    for one fractional step); the last rows and columns that do not fill a whole cell are left
    out (at most factor - 1 of them, under 0.2 % of a frame)."""
    import cv2

    height, width = image.shape[:2]
    k = min(width // size[0], height // size[1])
    if k >= 2:
        image = image[: height // k * k, : width // k * k]
        image = cv2.resize(image, (width // k, height // k), interpolation=cv2.INTER_AREA)
    if image.shape[1::-1] == tuple(size):
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _frame_cache_bytes() -> int:
    """``$DIFFTEX_FRAME_CACHE_MB`` in bytes (default 64 MB; 0 turns the cache off); anything
    but a number from 0 to FRAME_CACHE_MAX_MB is a :class:`CaptureError` naming the variable."""
    text = os.environ.get(FRAME_CACHE_ENV, "").strip()
    if not text:
        return DEFAULT_FRAME_CACHE_MB * 2**20
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 <= value <= FRAME_CACHE_MAX_MB:  # also false for nan
        raise CaptureError(
            f"{FRAME_CACHE_ENV}={text!r} is not a number of megabytes from 0 to "
            f"{FRAME_CACHE_MAX_MB}",
            FRAME_CACHE_ENV,
            fix=f"set {FRAME_CACHE_ENV} to e.g. {DEFAULT_FRAME_CACHE_MB}, 0 for "
            "no cache, or unset it",
        )
    return int(value * 2**20)


def _inside(root: Path, rel: str) -> Path | None:
    """``root/rel`` resolved, or None if it leaves ``root`` (absolute, '..', symlink)."""
    if not rel or Path(rel).is_absolute():
        return None
    try:
        resolved = (root / rel).resolve()
    except RuntimeError:  # a symlink loop (Python < 3.13)
        return None
    try:
        resolved.relative_to(root.resolve())
    except ValueError:
        return None
    return resolved


def _bad_file_name(rel: str) -> str | None:
    """Why ``rel`` cannot name a file on this system (NUL byte, unencodable, too long), or None."""
    if "\0" in rel:
        return "contains a NUL character"
    try:
        encoded = os.fsencode(rel)
    except UnicodeEncodeError:
        return "is not encodable as a file name"
    if any(len(part) > 255 for part in encoded.split(b"/")) or len(encoded) > 4000:
        return "is too long for a file name"
    return None


def _quaternion(value, name: str, path: Path, mark) -> np.ndarray:
    line, col = mark
    if (
        not isinstance(value, list)
        or len(value) != 4
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise CaptureError(
            f"{name} must be a list of four numbers [w, x, y, z]",
            path,
            line,
            col,
            fix="write orientation: [w, x, y, z]",
        )
    marks = getattr(value, "item_marks", None) or [mark] * 4
    for k, v in enumerate(value):
        try:
            number = float(v)
        except OverflowError:  # an integer of 400 digits
            number = math.inf
        # a unit quaternion written out: a component beyond QUATERNION_LIMIT is a corrupt file
        if not abs(number) <= QUATERNION_LIMIT:
            raise CaptureError(
                f"{name} has a non-finite value or one beyond "
                f"{QUATERNION_LIMIT:g} (component {k}: {_short_number(v)})",
                path,
                *marks[k],
                fix="fix or remove this frame's orientation",
            )
    q = np.array(value, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        raise CaptureError(
            f"{name} is a zero quaternion",
            path,
            line,
            col,
            fix="fix or remove this frame's orientation",
        )
    return q / norm


def _camera(node: Node) -> Camera:
    """The camera block, with intrinsics bounded by the image size: a focal length or principal
    point far outside them makes the fitter's matrices singular rather than giving a message."""
    node.check_keys(
        ["width", "height", "fx", "fy", "cx", "cy"], ["width", "height", "fx", "fy", "cx", "cy"]
    )
    width = node.get("width", int, minimum=1, maximum=MAX_SIDE)
    height = node.get("height", int, minimum=1, maximum=MAX_SIDE)
    side = max(width, height)
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    fx = node.get("fx", float, minimum=lo, maximum=hi)
    fy = node.get("fy", float, minimum=lo, maximum=hi)
    cx = node.get(
        "cx", float, minimum=-PRINCIPAL_RANGE * width, maximum=(1 + PRINCIPAL_RANGE) * width
    )
    cy = node.get(
        "cy", float, minimum=-PRINCIPAL_RANGE * height, maximum=(1 + PRINCIPAL_RANGE) * height
    )
    return Camera(width, height, fx, fy, cx, cy)


def _check_sensor(metadata: Node) -> None:
    """Type and range of every ``metadata.sensor`` key that a stage reads (others are carried
    along unread): a negative noise or a vignetting of -10 would otherwise give a wrong texture
    without a word."""
    if metadata.data.get("sensor") is None:
        return
    sensor = metadata.child("sensor")
    values = {}
    for key, (kind, minimum, maximum) in SENSOR_KEYS.items():
        if sensor.has(key):
            values[key] = sensor.get(key, kind, minimum=minimum, maximum=maximum)
    white = values.get("white_level", 1.0)
    for key in ("read_noise", "shot_noise", "gain"):
        if values.get(key, 0.0) > white:
            sensor.fail(
                f"{sensor.context}.{key} = {values[key]} exceeds the white level "
                f"({white:g}): noise larger than the whole signal range",
                key,
                fix="give noise in the units of white_level (1 = clipping without one)",
            )
    if values.get("black_level", 0.0) >= white:
        sensor.fail(
            f"{sensor.context}.black_level must be below the white level ({white:g})",
            "black_level",
            fix="give black_level and white_level in the same units",
        )
    if "tone_curve" in values and values["tone_curve"].lower() not in TONE_CURVES:
        sensor.fail(
            f"{sensor.context}.tone_curve must be one of {', '.join(TONE_CURVES)}, "
            f"not {values['tone_curve']!r}",
            "tone_curve",
            fix="write tone_curve: srgb (8/16-bit phone frames) or linear",
        )


def open_capture(directory: str | Path, pixel_budget: int | None = None) -> Capture:
    """Load and check a capture directory; raises :class:`CaptureError` with file:line.

    Frames whose header promises more than ``pixel_budget`` pixels are refused undecoded
    (None: ``$DIFFTEX_PIXEL_BUDGET``, else DEFAULT_PIXEL_BUDGET)."""
    if pixel_budget is None:
        pixel_budget = configured_pixel_budget()
    _frame_cache_bytes()  # a bad $DIFFTEX_FRAME_CACHE_MB is refused before any work
    root = Path(directory)
    if not root.is_dir():
        raise CaptureError(
            "capture directory not found", root, fix="pass a directory holding capture.yaml"
        )
    yaml_path = root / CAPTURE_FILE
    if not yaml_path.exists():
        raise CaptureError(
            f"no {CAPTURE_FILE} in the capture directory",
            root,
            fix="run 'difftex import' on a folder of photos or write capture.yaml",
        )
    data = load_yaml(yaml_path)
    node = Node(data, yaml_path, error=CaptureError)
    node.check_keys(
        ["difftex_capture", "camera", "reference", "frames", "metadata"],
        required=["difftex_capture", "frames"],
    )
    version = node.get("difftex_capture", int)
    if version != 1:
        node.fail(
            f"unsupported capture version {version}",
            "difftex_capture",
            fix="this difftex reads difftex_capture: 1",
        )
    camera = None
    cam_node = node.child("camera", None)
    if cam_node is not None:
        cam_node.check_keys(
            ["width", "height", "fx", "fy", "cx", "cy"], ["width", "height", "fx", "fy", "cx", "cy"]
        )
        camera = _camera(cam_node)
    metadata = node.get("metadata", (dict, type(None)), {}) or {}
    if "sensor" in metadata:
        _check_sensor(
            Node(metadata, yaml_path, "metadata", node.value_mark("metadata"), CaptureError)
        )
    frames: list[Frame] = []
    items = node.items_of("frames")
    if not items:
        node.fail("the capture has no frames", "frames", fix="list at least one frame")
    for i, (item, mark) in enumerate(items):
        fnode = Node(item, yaml_path, f"frames[{i}]", mark, CaptureError)
        fnode.check_keys(["image", "time", "orientation"], ["image"])
        rel = fnode.get("image", str)
        bad = _bad_file_name(rel)
        if bad:
            fnode.fail(f"frame path {rel!r} {bad}", "image", fix="rename the frame file")
        resolved = _inside(root, rel)
        if resolved is None:
            fnode.fail(
                f"frame path {rel!r} leaves the capture directory",
                "image",
                fix="use a path relative to the capture, without '..'",
            )
        if Path(rel).suffix.lower() not in IMAGE_SUFFIXES:
            fnode.fail(
                f"frame {rel!r} is not an image ({', '.join(IMAGE_SUFFIXES)})",
                "image",
                fix="use PNG, JPEG, TIFF or EXR frames",
            )
        time = fnode.get("time", float, None)
        orientation = None
        if fnode.has("orientation") and fnode.data["orientation"] is not None:
            orientation = _quaternion(
                fnode.data["orientation"],
                f"frames[{i}].orientation",
                yaml_path,
                fnode.value_mark("orientation"),
            )
        frames.append(Frame(i, rel, resolved, time, orientation))
    reference = node.get("reference", int, 0, minimum=0)
    if reference >= len(frames):
        node.fail(
            f"reference {reference} is out of range (there are {len(frames)} frames)",
            "reference",
            fix=f"use an index from 0 to {len(frames) - 1}",
        )
    unusable: dict[int, str] = {}
    for frame in frames:
        try:
            if not frame.path.is_file():
                raise FrameError("image file not found", frame.path, fix="check the frame path")
            check_frame_file(frame.path, pixel_budget)  # by its size first, then its header
        except FrameError as exc:
            unusable[frame.index] = exc.message
        except OSError as exc:
            unusable[frame.index] = f"cannot read image: {exc.strerror or exc}"
    ref = frames[reference]
    if reference in unusable:
        raise CaptureError(
            f"the reference frame is unusable: {unusable[reference]}",
            ref.path,
            fix="repair it or choose another frame as 'reference' in capture.yaml",
        )
    try:
        ref_image = _three_channels(read_image(ref.path, pixel_budget), ref.path)
    except FrameError as exc:
        raise CaptureError(
            f"the reference frame is unusable: {exc.message}",
            ref.path,
            fix="repair it or choose another frame as 'reference' in capture.yaml",
        ) from None
    height, width = ref_image.shape[:2]
    if camera is not None and (camera.width, camera.height) != (width, height):
        cam_node.fail(
            f"camera is {camera.width}x{camera.height} but the reference frame is {width}x{height}",
            fix="make camera width/height match the frames",
        )
    truth = _open_truth(root, len(frames))
    return Capture(
        root=root,
        frames=frames,
        reference=reference,
        camera=camera,
        width=width,
        height=height,
        dtype=ref_image.dtype,
        truth=truth,
        metadata=dict(metadata),
        unusable=unusable,
        pixel_budget=pixel_budget,
    )


#: truth coordinates and matrix entries beyond this are a corrupt file, not a geometry
TRUTH_LIMIT = 1e12


def _numbers(value, shape) -> bool:
    """Whether ``value`` is nested lists of numbers (not booleans, not strings) of ``shape``."""
    if not shape:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return (
        isinstance(value, list)
        and len(value) == shape[0]
        and all(_numbers(v, shape[1:]) for v in value)
    )


def _matrix(value, shape, name, path, mark) -> np.ndarray:
    m = None
    if _numbers(value, shape):
        try:
            m = np.array(value, dtype=np.float64)
        except OverflowError:  # an integer of 400 digits
            m = None
    if (
        m is None
        or m.shape != shape
        or not np.all(np.isfinite(m))
        or np.any(np.abs(m) > TRUTH_LIMIT)
    ):
        what = f"a {shape[0]}x{shape[1]} matrix" if len(shape) == 2 else f"{shape[0]} numbers"
        raise CaptureError(
            f"{name} must be {what} of finite numbers (at most {TRUTH_LIMIT:g} in size)",
            path,
            *mark,
            fix="regenerate the ground truth",
        )
    return m


def _open_truth(root: Path, n_frames: int | None) -> Truth | None:
    """The capture's truth file, or None; ``n_frames`` None (validating the file alone) skips
    the check of its frame count."""
    path = root / TRUTH_FILE
    if not path.exists():
        return None
    data = load_yaml(path)
    node = Node(data, path, error=CaptureError)
    if node.get("difftex_truth", int, None) != 1:
        node.fail(
            "missing or unsupported difftex_truth version",
            "difftex_truth",
            fix="this difftex reads difftex_truth: 1",
        )
    truth = Truth(root=path.parent, raw=dict(data))
    if node.has("material_corners"):
        truth.material_corners = _matrix(
            node.data["material_corners"],
            (4, 2),
            "material_corners",
            path,
            node.value_mark("material_corners"),
        )
    if node.has("frames"):
        items = node.items_of("frames")
        if n_frames is not None and len(items) != n_frames:
            node.fail(
                f"truth lists {len(items)} frames but the capture has {n_frames}",
                "frames",
                fix="regenerate the ground truth",
            )
        for i, (item, mark) in enumerate(items):
            fnode = Node(item, path, f"frames[{i}]", mark, CaptureError)
            h = fnode.data.get("homography")
            truth.homographies.append(
                None
                if h is None
                else _matrix(
                    h, (3, 3), f"frames[{i}].homography", path, fnode.value_mark("homography")
                )
            )
            q = fnode.data.get("orientation_true")
            truth.orientations_true.append(
                None
                if q is None
                else _matrix(
                    q,
                    (4,),
                    f"frames[{i}].orientation_true",
                    path,
                    fnode.value_mark("orientation_true"),
                )
            )
    return truth
