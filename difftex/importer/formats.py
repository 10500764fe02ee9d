"""The importer's file types, log formats and format version, in a module of their own that
imports nothing: ``difftex``'s command line (``import``'s choices) and ``run --capture``
(:func:`difftex.importer.implicit.capture_source`) read them without importing the importer
itself, and with it numpy and OpenCV. The importer's modules re-export them where they were."""

from __future__ import annotations

#: version of what the importer writes (bump when frames or metadata change meaning)
IMPORT_FORMAT = 1
#: orientation logs (--log-format) and how their clock is matched to the frames' (--sync)
LOG_FORMATS = ("auto", "android", "ios")
SYNC_MODES = ("auto", "relative", "epoch")
HEIF_SUFFIXES = (".heic", ".heif")
#: what OpenCV decodes (HEIC through pillow-heif); Netpbm (.ppm/.pgm/.pnm/.pbm) is what
#: camera tools and ImageMagick often export
PHOTO_SUFFIXES = (
    (".jpg", ".jpeg", ".png", ".tif", ".tiff")
    + HEIF_SUFFIXES
    + (".webp", ".bmp", ".ppm", ".pgm", ".pnm", ".pbm")
)
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".3gp", ".mts")
