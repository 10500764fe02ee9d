"""What photo and video imports share: orientations from a log, the reference frame, the result."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry as quat
from ..capture import FOCAL_RANGE, Camera
from ..errors import CaptureError
from .exif import FULL_FRAME_DIAGONAL_MM
from .orientation_logs import OrientationLog, synchronise

log = logging.getLogger("difftex.importer")
WORLD_UP = np.array([0.0, 0.0, 1.0])
#: above this angle between the mean view direction and the vertical, the sample is taken to
#: stand on a wall, and the mean view direction stands in for its normal
WALL_ANGLE_DEG = 45.0


@dataclass
class ImportResult:
    """What an import wrote, for the CLI's summary line and for callers."""

    out: Path
    kind: str  # "photos" or "video"
    frames: int
    reference: int
    reference_name: str
    oriented: int  # frames with an orientation
    camera: dict | None
    skipped: dict = field(default_factory=dict)  # source name -> reason
    metadata: dict = field(default_factory=dict)

    def summary(self) -> str:
        hint = self.metadata.get("camera_hint")
        cam = (
            f"fx {self.camera['fx']:.1f} px from {self.metadata.get('camera_from')}"
            if self.camera
            else "no intrinsics (default field of view" + (f"; {hint}" if hint else "") + ")"
        )
        skipped = f", {len(self.skipped)} skipped" if self.skipped else ""
        what = "a photo folder" if self.kind == "photos" else "a video"
        return (
            f"imported {self.frames} frames from {what} into {self.out} "
            f"({self.oriented} with orientation, reference {self.reference} = "
            f"{self.reference_name}, {cam}{skipped})"
        )


def view_direction(q) -> np.ndarray:
    """World direction from the surface towards the camera: ``R @ [0, 0, 1]``."""
    return quat.camera_direction(q)


def most_fronto_parallel(orientations: list) -> tuple[int, str]:
    """Index of the frame that looks most squarely at the sample, and why.

    The sample's normal is taken as the vertical (a sample lying on a table), unless the mean
    view direction is more than WALL_ANGLE_DEG from it (a sample on a wall): then the mean view
    direction stands in for the normal.
    """
    known = [(i, view_direction(q)) for i, q in enumerate(orientations) if q is not None]
    dirs = np.array([d for _, d in known])
    mean = dirs.mean(axis=0)
    normal, basis = WORLD_UP, "the vertical"
    if np.linalg.norm(mean) > 1e-6:
        mean = mean / np.linalg.norm(mean)
        if math.degrees(math.acos(np.clip(mean @ WORLD_UP, -1, 1))) > WALL_ANGLE_DEG:
            normal, basis = mean, "the mean view direction"
    cosines = dirs @ normal
    best = int(np.argmax(cosines))
    angle = math.degrees(math.acos(float(np.clip(cosines[best], -1.0, 1.0))))
    return known[best][0], f"most fronto-parallel: camera axis {angle:.1f} deg from {basis}"


def choose_reference(
    reference, names: list[str], orientations: list, source: Path
) -> tuple[int, str]:
    """``reference``: None (automatic), an index, or a source file name / stem."""
    n = len(names)
    if reference is not None and str(reference).strip() != "":
        text = str(reference).strip()
        if text.lstrip("-").isdigit():
            index = int(text)
            if not 0 <= index < n:
                raise CaptureError(
                    f"--reference {index} is out of range ({n} frames imported)",
                    source,
                    fix=f"use an index from 0 to {n - 1}, or a file name",
                )
            return index, "given by index"
        lowered = text.lower()
        for i, name in enumerate(names):
            if name.lower() == lowered or Path(name).stem.lower() == lowered:
                return i, "given by name"
        raise CaptureError(
            f"--reference {text!r} names no imported frame",
            source,
            fix=f"use a file name from the folder (e.g. {names[0]}) or an index from 0 to {n - 1}",
        )
    if any(q is not None for q in orientations):
        return most_fronto_parallel(orientations)
    return 0, "first frame (no orientation known)"


def orientations_from_log(
    orientation_log: OrientationLog | None,
    times_relative: list,
    times_absolute: list | None,
    time_offset: float,
    sync: str,
) -> tuple[list, dict | None]:
    if orientation_log is None:
        return [None] * len(times_relative), None
    result = synchronise(
        orientation_log, times_relative, times_absolute, time_offset=time_offset, mode=sync
    )
    return result.orientations, result.info


def camera_block(width: int, height: int, focal_px: float | None) -> dict | None:
    """The capture's camera block, or None (the default field of view) when the focal length is
    missing or outside what a capture may hold (an EXIF tag of 1e30 mm is a corrupt tag)."""
    if focal_px is None:
        return None
    side = max(width, height)
    if not FOCAL_RANGE[0] * side <= focal_px <= FOCAL_RANGE[1] * side:  # also false for nan
        log.warning(
            "a focal length of %g px is no lens for a %dx%d image; using the default "
            "field of view (pass --hfov)",
            focal_px,
            width,
            height,
        )
        return None
    return {
        "width": width,
        "height": height,
        "fx": focal_px,
        "fy": focal_px,
        "cx": width / 2 - 0.5,
        "cy": height / 2 - 0.5,
    }


def focal_from_hfov(width: int, hfov_deg: float) -> float:
    return Camera.default(width, 1, hfov_deg).fx


def focal_from_35mm(width: int, height: int, focal_35mm: float) -> float:
    """fx in pixels from a 35 mm equivalent focal length. By the diagonal (43.27 mm to the
    image's diagonal), as the equivalence is defined (CIPA DC-004); by the width (36 mm) it
    would be off by the aspect ratio's crop: 4:3 photos cover less than 3:2 film's width."""
    return focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM


def intrinsics_hint(focal_mm: float | None = None) -> str:
    """What to pass when an import finds no intrinsics (then the default field of view, whose
    error bends the fitted rectangle, is used)."""
    if focal_mm:
        return (
            f"EXIF gives FocalLength {focal_mm:g} mm but not the sensor size: pass "
            f"--sensor-width-mm W (the sensor's long side), --focal-35mm F (the 35 mm "
            f"equivalent) or --hfov DEG"
        )
    return (
        "pass --focal-35mm F (the 35 mm equivalent focal length from the phone's "
        "specifications) or --hfov DEG"
    )


def check_options(
    time_offset: float,
    hfov: float | None,
    source: Path,
    *,
    sensor_width_mm: float | None = None,
    blur_ratio: float | None = None,
    focal_35mm: float | None = None,
) -> None:
    """Refuse command-line numbers that no capture can use (nan, inf, out of range)."""
    if focal_35mm is not None and not 2.0 <= focal_35mm <= 2000.0:
        raise CaptureError(
            f"--focal-35mm {focal_35mm:g} is not a focal length",
            source,
            fix="pass the 35 mm equivalent focal length in millimetres "
            "(2 to 2000, e.g. 26 for a phone's main camera)",
        )
    if hfov is not None and focal_35mm is not None:
        raise CaptureError(
            "--hfov and --focal-35mm both given", source, fix="pass only one of them"
        )
    if sensor_width_mm is not None and not 0.5 <= sensor_width_mm <= 100.0:
        raise CaptureError(
            f"--sensor-width-mm {sensor_width_mm:g} is not a sensor width",
            source,
            fix="pass the sensor's long side in millimetres (0.5 to 100)",
        )
    if blur_ratio is not None and not 0.0 <= blur_ratio <= 1.0:
        raise CaptureError(
            f"--blur-ratio {blur_ratio:g} must be from 0 to 1",
            source,
            fix="pass e.g. --blur-ratio 0.3 (0 keeps every frame)",
        )
    if not math.isfinite(time_offset):
        raise CaptureError(
            "--time-offset must be a finite number of seconds",
            source,
            fix="pass e.g. --time-offset -1.5",
        )
    if hfov is not None and not 1.0 <= hfov <= 179.0:
        raise CaptureError(
            f"--hfov {hfov:g} is not a field of view",
            source,
            fix="pass the horizontal field of view in degrees (1 to 179)",
        )
