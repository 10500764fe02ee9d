"""What photos say about themselves: EXIF time, orientation and focal length (through Pillow).

Pillow reads EXIF from JPEG, PNG (eXIf), TIFF and, with the optional ``pillow-heif`` package
registered, HEIC/HEIF. Without Pillow the importer still works, minus EXIF (one warning).
Pixels are decoded by OpenCV, as the rest of difftex reads frames; only HEIC pixels come from
pillow-heif. OpenCV's ``IMREAD_UNCHANGED`` ignores the EXIF orientation, so
:func:`apply_orientation` turns the pixels upright itself.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from .formats import HEIF_SUFFIXES

log = logging.getLogger("difftex.importer")

TAG_ORIENTATION = 0x0112
TAG_DATETIME = 0x0132
TAG_EXIF_IFD = 0x8769
TAG_DATETIME_ORIGINAL = 0x9003
TAG_OFFSET_TIME_ORIGINAL = 0x9011
TAG_SUBSEC_TIME_ORIGINAL = 0x9291
TAG_FOCAL_LENGTH = 0x920A
TAG_PIXEL_X_DIMENSION = 0xA002
TAG_FOCAL_PLANE_X_RESOLUTION = 0xA20E
TAG_FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
TAG_FOCAL_LENGTH_35MM = 0xA405
#: FocalPlaneResolutionUnit -> millimetres (2 inch, 3 centimetre; 4 mm and 5 um are common
#: extensions)
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
#: the diagonal of a 36 x 24 mm frame: "35 mm equivalent" focal lengths scale with the diagonal
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

_warned = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(message)


def pillow():
    """The PIL.Image module, or None (EXIF is then unavailable)."""
    try:
        from PIL import Image
    except ImportError:
        _warn_once(
            "pillow",
            "Pillow is not installed: EXIF time, orientation and focal length "
            "are ignored (pip install pillow)",
        )
        return None
    return Image


def heif_available() -> bool:
    """True if HEIC/HEIF photos can be read (the optional package ``pillow-heif``)."""
    if pillow() is None:
        return False
    try:
        import pillow_heif
    except ImportError:
        return False
    pillow_heif.register_heif_opener()
    return True


@dataclass
class PhotoInfo:
    """The EXIF fields the importer uses; every one may be missing."""

    orientation: int = 1
    datetime_original: str | None = None
    subsec: str | None = None
    offset: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_xres: float | None = None
    focal_plane_unit: int | None = None
    pixel_x_dimension: int | None = None

    def timestamp(self) -> tuple[float | None, bool]:
        """(Unix time of DateTimeOriginal + SubSecTimeOriginal, whether the zone was known).

        Without OffsetTimeOriginal the time is taken in this computer's local time zone (the
        phone's zone is not recorded); a relative synchronisation does not care.
        """
        if not self.datetime_original:
            return None, False
        try:
            dt = datetime.strptime(self.datetime_original.strip()[:19], "%Y:%m:%d %H:%M:%S")
        except ValueError:
            return None, False
        digits = "".join(ch for ch in (self.subsec or "") if ch.isdigit())
        if digits:
            dt = dt + timedelta(seconds=float("0." + digits))
        zone = _parse_offset(self.offset)
        if zone is not None:
            return dt.replace(tzinfo=zone).timestamp(), True
        return dt.timestamp(), False


def _parse_offset(text: str | None):
    if not text:
        return None
    text = text.strip()
    try:
        sign = -1 if text[0] == "-" else 1
        hours, minutes = text.lstrip("+-").split(":")
        return timezone(sign * timedelta(hours=int(hours), minutes=int(minutes)))
    except (ValueError, IndexError):
        return None


def _number(value) -> float | None:
    if isinstance(value, tuple) and len(value) == 2:  # (numerator, denominator) in old Pillows
        value = value[0] / value[1] if value[1] else math.nan
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def _text(value) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("ascii", "ignore")
    if isinstance(value, str):
        value = value.strip("\x00 ")
        return value or None
    return None


def read_info(path: str | Path) -> PhotoInfo:
    """EXIF of ``path``; a file Pillow cannot parse gives an empty PhotoInfo (no error)."""
    path = Path(path)
    image_module = pillow()
    if image_module is None:
        return PhotoInfo()
    if path.suffix.lower() in HEIF_SUFFIXES and not heif_available():
        return PhotoInfo()
    try:
        with image_module.open(path) as img:
            exif = img.getexif()
    except Exception as exc:  # Pillow raises many types for foreign or broken files
        log.debug("no EXIF from %s: %s", path, exc)
        return PhotoInfo()
    try:
        sub = exif.get_ifd(TAG_EXIF_IFD)
    except Exception:
        sub = {}

    def get(tag):
        value = sub.get(tag)
        return exif.get(tag) if value is None else value

    orientation = get(TAG_ORIENTATION)
    try:
        orientation = int(orientation) if orientation is not None else 1
    except (TypeError, ValueError):
        orientation = 1
    if orientation not in range(1, 9):
        orientation = 1
    unit = get(TAG_FOCAL_PLANE_RESOLUTION_UNIT)
    pixel_x = get(TAG_PIXEL_X_DIMENSION)
    return PhotoInfo(
        orientation=orientation,
        datetime_original=_text(get(TAG_DATETIME_ORIGINAL)) or _text(get(TAG_DATETIME)),
        subsec=_text(get(TAG_SUBSEC_TIME_ORIGINAL)),
        offset=_text(get(TAG_OFFSET_TIME_ORIGINAL)),
        focal_mm=_number(get(TAG_FOCAL_LENGTH)),
        focal_35mm=_number(get(TAG_FOCAL_LENGTH_35MM)),
        focal_plane_xres=_number(get(TAG_FOCAL_PLANE_X_RESOLUTION)),
        focal_plane_unit=int(unit) if isinstance(unit, int) else None,
        pixel_x_dimension=int(pixel_x) if isinstance(pixel_x, int) and pixel_x > 0 else None,
    )


def swaps_axes(orientation: int) -> bool:
    """EXIF orientations 5-8 turn the picture by 90 degrees (width and height swap)."""
    return orientation in (5, 6, 7, 8)


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Pixels as a viewer shows them for EXIF ``orientation`` (1-8), as Pillow's exif_transpose."""
    ops = {
        1: lambda a: a,
        2: lambda a: a[:, ::-1],  # mirror left-right
        3: lambda a: a[::-1, ::-1],  # rotate 180
        4: lambda a: a[::-1],  # mirror top-bottom
        5: lambda a: np.swapaxes(a, 0, 1),  # transpose
        6: lambda a: np.rot90(a, -1),  # rotate 90 clockwise
        7: lambda a: np.swapaxes(a[::-1, ::-1], 0, 1),  # transverse
        8: lambda a: np.rot90(a, 1),  # rotate 90 counter-clockwise
    }
    return np.ascontiguousarray(ops.get(orientation, ops[1])(image))


def focal_length_px(
    info: PhotoInfo,
    width: int,
    height: int,
    stored_width: int,
    sensor_width_mm: float | None = None,
) -> tuple[float | None, str | None]:
    """Focal length in pixels of the upright ``width`` x ``height`` image, and how it was found.

    In order: FocalLength with ``sensor_width_mm`` (the long side of the sensor, the image
    covering it); FocalLength with FocalPlaneXResolution (pixels per unit on the sensor, scaled
    from PixelXDimension to the stored width); FocalLengthIn35mmFilm, scaled by the diagonal.
    """
    if info.focal_mm and sensor_width_mm:
        return (
            info.focal_mm * max(width, height) / sensor_width_mm,
            f"FocalLength {info.focal_mm:g} mm on a {sensor_width_mm:g} mm wide sensor",
        )
    unit_mm = _UNIT_MM.get(info.focal_plane_unit or 2)
    if info.focal_mm and info.focal_plane_xres and unit_mm:
        scale = stored_width / info.pixel_x_dimension if info.pixel_x_dimension else 1.0
        f = info.focal_mm * info.focal_plane_xres / unit_mm * scale
        return f, f"FocalLength {info.focal_mm:g} mm and FocalPlaneXResolution"
    if info.focal_35mm:
        f = info.focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
        return f, f"FocalLengthIn35mmFilm {info.focal_35mm:g} mm"
    return None, None


def decode_heif(path: Path) -> np.ndarray:
    """HEIC/HEIF pixels as 8-bit BGR, upright (libheif applies the file's own rotation)."""
    image_module = pillow()
    with image_module.open(path) as img:
        rgb = np.asarray(img.convert("RGB"))
    return np.ascontiguousarray(rgb[:, :, ::-1])
