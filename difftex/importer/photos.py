"""Import a folder of photos (JPEG, PNG, TIFF; HEIC/HEIF with pillow-heif; WebP, BMP).

Order: EXIF DateTimeOriginal (+ SubSecTimeOriginal), then natural file-name order (IMG_2 before
IMG_10); photos without an EXIF time come after those with one. Frames are copied (or hard
linked) byte for byte, so a PNG folder imports pixel-identical; a frame is re-encoded, as PNG,
only when its EXIF orientation must be applied, its format is one difftex frames cannot be
(HEIC, WebP, BMP), or it is grey or has alpha. A photo that cannot be decoded, or whose size or
bit depth differs from most photos', is skipped with a warning naming it.
"""

from __future__ import annotations

import logging
import re
import statistics
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CaptureError, FrameError
from ..imageio import IMAGE_SUFFIXES, read_image
from . import exif
from .assemble import (
    ImportResult,
    camera_block,
    check_options,
    choose_reference,
    focal_from_35mm,
    focal_from_hfov,
    intrinsics_hint,
    orientations_from_log,
)
from .formats import PHOTO_SUFFIXES
from .orientation_logs import OrientationLog
from .writer import CaptureWriter, capture_document

log = logging.getLogger("difftex.importer")

#: formats OpenCV reads but capture frames may not be: re-encoded as PNG
_CONVERTED_FORMATS = tuple(s for s in PHOTO_SUFFIXES if s not in IMAGE_SUFFIXES)


@dataclass
class Photo:
    path: Path
    info: exif.PhotoInfo
    height: int  # upright
    width: int
    dtype: np.dtype
    stored_width: int  # before the EXIF orientation is applied
    convert: str | None  # why the pixels must be re-encoded, or None to copy them
    time_abs: float | None
    zone_known: bool

    @property
    def key(self) -> tuple:
        return (self.height, self.width, np.dtype(self.dtype).name)


def natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name.lower())]


def list_photo_files(folder: Path) -> list[Path]:
    """Photos directly in ``folder`` (not in sub-folders), hidden files left out."""
    files = [
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in PHOTO_SUFFIXES
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


def suffixes_found(folder: Path, limit: int = 6) -> list[str]:
    """The file suffixes directly in ``folder`` (hidden files left out), most frequent first,
    for a message that says why nothing there was taken."""
    counts: dict[str, int] = {}
    try:
        for p in folder.iterdir():
            if p.is_file() and not p.name.startswith("."):
                suffix = p.suffix.lower() or "(no suffix)"
                counts[suffix] = counts.get(suffix, 0) + 1
    except OSError:
        return []
    ranked = sorted(counts, key=lambda k: (-counts[k], k))
    return ranked[:limit] + ([f"{len(ranked) - limit} more"] if len(ranked) > limit else [])


def decode_photo(path: Path) -> np.ndarray:
    """Pixels as stored (OpenCV, BGR), or upright for HEIC; raises :class:`FrameError`."""
    if path.suffix.lower() in exif.HEIF_SUFFIXES:
        if not exif.heif_available():
            raise FrameError(
                "HEIC/HEIF needs the optional package pillow-heif",
                path,
                fix="pip install pillow-heif, or export the photos as JPEG",
            )
        try:
            return exif.decode_heif(path)
        except Exception as exc:
            raise FrameError(
                f"cannot decode HEIC/HEIF ({exc})", path, fix="re-export the photo"
            ) from None
    return read_image(path)


def _upright_bgr(image: np.ndarray, orientation: int) -> np.ndarray:
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 2:
        image = cv2.cvtColor(np.ascontiguousarray(image[:, :, 0]), cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = np.ascontiguousarray(image[:, :, :3])
    return exif.apply_orientation(image, orientation)


def _probe(path: Path) -> Photo:
    image = decode_photo(path)
    heif = path.suffix.lower() in exif.HEIF_SUFFIXES
    info = exif.read_info(path)
    orientation = 1 if heif else info.orientation  # libheif already turned HEIC pixels upright
    reasons = []
    if orientation != 1:
        reasons.append(f"EXIF orientation {orientation}")
    if path.suffix.lower() in _CONVERTED_FORMATS:
        reasons.append(f"{path.suffix.lower()[1:].upper()} is not a frame format")
    if image.ndim == 2 or image.shape[2] == 2:
        reasons.append("grey")
    elif image.shape[2] == 4:
        reasons.append("alpha channel dropped")
    h, w = image.shape[:2]
    if exif.swaps_axes(orientation):
        h, w = w, h
    time_abs, zone_known = info.timestamp()
    return Photo(
        path=path,
        info=info,
        height=h,
        width=w,
        dtype=image.dtype,
        stored_width=image.shape[1],
        convert="; ".join(reasons) or None,
        time_abs=time_abs,
        zone_known=zone_known,
    )


def _safe_stem(name: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem).strip("._")
    return stem[:60] or "frame"


def probe_folder(folder: Path) -> tuple[list[Photo], dict[str, str]]:
    """Readable photos of one size and bit depth, in capture order; skipped name -> reason."""
    files = list_photo_files(folder)
    if not files:
        found = suffixes_found(folder)
        held = f"it holds {', '.join(found)} files" if found else "it holds no files"
        raise CaptureError(
            f"no photos in the folder ({held})",
            folder,
            fix=f"pass a folder of {', '.join(PHOTO_SUFFIXES)} photos, or a video",
        )
    photos, skipped = [], {}
    for path in files:
        try:
            photos.append(_probe(path))
        except FrameError as exc:
            skipped[path.name] = exc.message
    if not photos:
        raise CaptureError(
            f"none of the {len(files)} photos can be read ("
            + "; ".join(f"{k}: {v}" for k, v in list(skipped.items())[:5])
            + ")",
            folder,
            fix="re-export the photos as JPEG or PNG",
        )
    counts: dict[tuple, int] = {}
    for p in photos:
        counts[p.key] = counts.get(p.key, 0) + 1
    majority = max(counts, key=lambda k: (counts[k], -[p.key for p in photos].index(k)))
    kept = []
    for p in photos:
        if p.key == majority:
            kept.append(p)
        else:
            skipped[p.path.name] = (
                f"is {p.width}x{p.height} {p.key[2]} but most photos are "
                f"{majority[1]}x{majority[0]} {majority[2]}"
            )
    if skipped:
        log.warning(
            "%s: skipped %d of %d photos: %s",
            folder,
            len(skipped),
            len(files),
            "; ".join(f"{name} ({why})" for name, why in skipped.items()),
        )
    kept.sort(key=lambda p: (p.time_abs is None, p.time_abs or 0.0, natural_key(p.path.name)))
    return kept, skipped


def _focal(
    photos: list[Photo],
    hfov: float | None,
    sensor_width_mm: float | None,
    focal_35mm: float | None = None,
):
    """(fx in pixels or None, where it came from, the hint when None)."""
    width, height = photos[0].width, photos[0].height
    if hfov is not None:
        return focal_from_hfov(width, hfov), f"--hfov {hfov:g} deg", None
    if focal_35mm is not None:
        return focal_from_35mm(width, height, focal_35mm), f"--focal-35mm {focal_35mm:g} mm", None
    found = [
        exif.focal_length_px(p.info, p.width, p.height, p.stored_width, sensor_width_mm)
        for p in photos
    ]
    values = [f for f, _ in found if f]
    if not values:
        focal_mm = next((p.info.focal_mm for p in photos if p.info.focal_mm), None)
        if focal_mm:
            log.warning("%s", intrinsics_hint(focal_mm))
        return None, None, intrinsics_hint(focal_mm)
    focal = statistics.median(values)
    if (max(values) - min(values)) > 0.02 * focal:
        log.warning(
            "the photos' focal lengths differ (%.0f to %.0f px; zoom?): using the median %.0f px",
            min(values),
            max(values),
            focal,
        )
    how = next(h for f, h in found if f)
    return focal, f"EXIF {how}", None


def import_photos(
    folder: str | Path,
    out: str | Path,
    *,
    orientation_log: OrientationLog | None = None,
    time_offset: float = 0.0,
    sync: str = "auto",
    reference=None,
    link: bool = False,
    hfov: float | None = None,
    sensor_width_mm: float | None = None,
    focal_35mm: float | None = None,
    overwrite: bool = False,
) -> ImportResult:
    """Import a photo folder into capture directory ``out`` (refused unless absent or empty).

    Intrinsics, first found: ``hfov``; ``focal_35mm``; EXIF (:func:`exif.focal_length_px`);
    else none (the default field of view), with a hint in the metadata and the summary."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError("photo folder not found", folder, fix="pass an existing folder")
    check_options(time_offset, hfov, folder, sensor_width_mm=sensor_width_mm, focal_35mm=focal_35mm)
    photos, skipped = probe_folder(folder)
    first = next((p.time_abs for p in photos if p.time_abs is not None), None)
    times_rel = [None if p.time_abs is None else p.time_abs - first for p in photos]
    times_abs = [p.time_abs for p in photos]
    orientations, sync_info = orientations_from_log(
        orientation_log, times_rel, times_abs, time_offset, sync
    )
    names = [p.path.name for p in photos]
    ref, ref_rule = choose_reference(reference, names, orientations, folder)
    focal, camera_from, camera_hint = _focal(photos, hfov, sensor_width_mm, focal_35mm)
    camera = camera_block(photos[0].width, photos[0].height, focal)
    if camera is None and focal is not None:  # refused as no lens: say so, and what to pass
        camera_from, camera_hint = None, f"{camera_from} gives no lens; pass --hfov DEG"

    with CaptureWriter(out, overwrite=overwrite, source=folder) as writer:
        frames = []
        for i, (photo, t, q) in enumerate(zip(photos, times_rel, orientations)):
            stem = f"{i:04d}_{_safe_stem(photo.path.name)}"
            if photo.convert:
                image = _upright_bgr(
                    decode_photo(photo.path),
                    1
                    if photo.path.suffix.lower() in exif.HEIF_SUFFIXES
                    else photo.info.orientation,
                )
                suffix = ".tif" if image.dtype == np.float32 else ".png"
                rel = writer.write_image(image, stem + suffix)
            else:
                suffix = photo.path.suffix.lower()
                rel = (writer.link if link else writer.copy)(photo.path, stem + suffix)
            frames.append({"image": rel, "time": t, "orientation": q})
        metadata = {
            "source": str(folder.resolve()),
            "source_kind": "photos",
            "sources": names,
            "converted": {p.path.name: p.convert for p in photos if p.convert},
            "skipped": skipped,
            "camera_from": camera_from,
            "camera_hint": camera_hint,
            "reference_rule": ref_rule,
            "orientation": sync_info,
            "time_zone": (
                "EXIF OffsetTimeOriginal"
                if any(p.zone_known for p in photos)
                else "local time of the importing computer (no OffsetTimeOriginal)"
            )
            if first is not None
            else None,
        }
        if writer.link_fallbacks:
            log.warning(
                "%d frames were copied: hard links are impossible across file systems",
                writer.link_fallbacks,
            )
        doc = capture_document(
            frames, ref, camera, {k: v for k, v in metadata.items() if v not in (None, {}, [])}
        )
        writer.commit(doc)
    return ImportResult(
        out=Path(out),
        kind="photos",
        frames=len(frames),
        reference=ref,
        reference_name=names[ref],
        oriented=sum(q is not None for q in orientations),
        camera=camera,
        skipped=skipped,
        metadata=doc["metadata"],
    )
