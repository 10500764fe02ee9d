"""Importing real phone captures into capture format v1 (docs/import.md, DESIGN.md section 2).

``import_source`` takes a folder of photos or a video, and optionally an orientation log
(Android rotation vector or iOS CoreMotion CSV), and writes a capture directory.
``capture_source`` (with ``folder_has_images`` / ``import_folder`` / ``import_video_cached``)
lets ``difftex run --capture PATH`` import a plain photo folder or a video implicitly into the
cache. Framework code: imports no plugin and no Mitsuba.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import CaptureError
from .formats import PHOTO_SUFFIXES, VIDEO_SUFFIXES

if TYPE_CHECKING:
    from .assemble import ImportResult

#: the names this package exports from its modules, each module imported when one of its names
#: is first used (PEP 562): the command line (``difftex.importer.cli``) and ``run --capture
#: CAPTURE_DIR`` (``.implicit``) do without numpy, OpenCV and the rest of the importer
_EXPORTS = {
    "ImportResult": "assemble",
    "capture_source": "implicit",
    "folder_digest": "implicit",
    "folder_has_images": "implicit",
    "import_folder": "implicit",
    "import_video_cached": "implicit",
    "OrientationLog": "orientation_logs",
    "read_log": "orientation_logs",
    "synchronise": "orientation_logs",
    "import_photos": "photos",
    "import_video": "video",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = [
    "ImportResult",
    "OrientationLog",
    "PHOTO_SUFFIXES",
    "VIDEO_SUFFIXES",
    "capture_source",
    "folder_digest",
    "folder_has_images",
    "import_folder",
    "import_photos",
    "import_video_cached",
    "import_source",
    "import_video",
    "read_log",
    "synchronise",
]


def import_source(
    source,
    out,
    *,
    log=None,
    log_format: str = "auto",
    time_offset: float = 0.0,
    sync: str = "auto",
    reference=None,
    link: bool = False,
    fps: float | None = None,
    count: int | None = None,
    hfov: float | None = None,
    sensor_width_mm: float | None = None,
    focal_35mm: float | None = None,
    blur_ratio: float | None = None,
    overwrite: bool = False,
) -> ImportResult:
    """Import a photo folder or a video at ``source`` into capture directory ``out``.

    ``log``: an orientation CSV (read first, so a bad log fails before any frame is written).
    ``reference``: None (most fronto-parallel frame when orientations are known, else the
    first), an index into the imported frames, or a photo's file name.
    """
    from .orientation_logs import read_log
    from .photos import import_photos
    from .video import import_video

    source = Path(source)
    orientation_log = read_log(log, log_format) if log is not None else None
    if source.is_dir():
        if (source / "capture.yaml").exists():
            raise CaptureError(
                "this folder already is a capture (it has capture.yaml)",
                source,
                fix="pass it to 'difftex run --capture' as it is",
            )
        if fps is not None or count is not None:
            raise CaptureError(
                "--fps and --count apply to videos, not photo folders", source, fix="leave them out"
            )
        return import_photos(
            source,
            out,
            orientation_log=orientation_log,
            time_offset=time_offset,
            sync=sync,
            reference=reference,
            link=link,
            hfov=hfov,
            sensor_width_mm=sensor_width_mm,
            focal_35mm=focal_35mm,
            overwrite=overwrite,
        )
    if not source.exists():
        raise CaptureError(
            "source not found", source, fix="pass a folder of photos or a video file"
        )
    if source.suffix.lower() in PHOTO_SUFFIXES:
        raise CaptureError(
            "a single photo is not a capture", source, fix="pass the folder that holds the photos"
        )
    if source.suffix.lower() not in VIDEO_SUFFIXES:
        raise CaptureError(
            f"unknown source type {source.suffix or '(no suffix)'}",
            source,
            fix="pass a folder of photos or a video (" + ", ".join(VIDEO_SUFFIXES) + ")",
        )
    extra = {} if blur_ratio is None else {"blur_ratio": blur_ratio}
    return import_video(
        source,
        out,
        orientation_log=orientation_log,
        time_offset=time_offset,
        sync=sync,
        reference=reference,
        fps=fps,
        count=count,
        hfov=hfov,
        focal_35mm=focal_35mm,
        overwrite=overwrite,
        **extra,
    )
