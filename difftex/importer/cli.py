"""``difftex import SOURCE --out CAPTURE_DIR``: the command line of the importer.

:func:`register` adds the subcommand to difftex's argparse subparsers; errors are
:class:`difftex.errors.DifftexError` subclasses, which the difftex CLI turns into exit code 2.
"""

from __future__ import annotations

import argparse

from .formats import LOG_FORMATS, SYNC_MODES

DESCRIPTION = """\
Import a folder of phone photos (JPEG, PNG, TIFF; HEIC with pillow-heif) or a video (mp4, mov,
...) into a difftex capture directory, optionally with an orientation log (Android rotation
vector or iOS CoreMotion CSV) that gives each frame its orientation. See docs/import.md."""


def _run(args) -> int:
    from . import import_source

    result = import_source(
        args.source,
        args.out,
        log=args.log,
        log_format=args.log_format,
        time_offset=args.time_offset,
        sync=args.sync,
        reference=args.reference,
        link=args.frames == "link",
        fps=args.fps,
        count=args.count,
        hfov=args.hfov,
        sensor_width_mm=args.sensor_width_mm,
        focal_35mm=args.focal_35mm,
        blur_ratio=args.blur_ratio,
        overwrite=args.overwrite,
    )
    from ..console import note

    note(result.summary())
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``import`` to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser(
        "import",
        help="import phone photos or a video as a capture",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("source", metavar="SOURCE", help="a folder of photos, or a video file")
    p.add_argument(
        "--out",
        required=True,
        metavar="CAPTURE_DIR",
        help="capture directory to write (must be new or empty)",
    )
    p.add_argument("--log", metavar="FILE", help="orientation log CSV (docs/import.md)")
    p.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default="auto",
        help="android: rotation vector, device->ENU; ios: CoreMotion attitude "
        "(converted to ENU); auto: by the column names (default)",
    )
    p.add_argument(
        "--time-offset",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="seconds added to each frame's time before it is looked up in the log (default 0)",
    )
    p.add_argument(
        "--sync",
        choices=SYNC_MODES,
        default="auto",
        help="relative: times since the first frame / first log sample; epoch: EXIF "
        "times against an epoch-based log; auto (default): epoch when possible",
    )
    p.add_argument(
        "--reference",
        metavar="N|NAME",
        help="reference frame: index into the imported frames or a photo's file "
        "name (default: the most fronto-parallel frame, else the first)",
    )
    group = p.add_mutually_exclusive_group()
    group.add_argument("--fps", type=float, help="video: frames sampled per second")
    group.add_argument("--count", type=int, help="video: number of frames sampled (default 60)")
    p.add_argument(
        "--blur-ratio",
        type=float,
        default=None,
        metavar="R",
        help="video: drop a frame whose sharpness is below R times its "
        "neighbours' median (default 0.3)",
    )
    frames = p.add_mutually_exclusive_group()
    frames.add_argument(
        "--copy",
        dest="frames",
        action="store_const",
        const="copy",
        help="copy photo files into the capture (default)",
    )
    frames.add_argument(
        "--link",
        dest="frames",
        action="store_const",
        const="link",
        help="hard-link photo files instead of copying (copied where impossible)",
    )
    p.set_defaults(frames="copy")
    p.add_argument(
        "--hfov",
        type=float,
        metavar="DEG",
        help="horizontal field of view, overriding EXIF (videos have none)",
    )
    p.add_argument(
        "--sensor-width-mm",
        type=float,
        metavar="MM",
        help="sensor width (its long side), with EXIF FocalLength, for the intrinsics",
    )
    p.add_argument(
        "--focal-35mm",
        type=float,
        metavar="MM",
        help="35 mm equivalent focal length (a phone's specifications give it, "
        "e.g. 26), overriding EXIF; works for videos too",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a previous difftex import in CAPTURE_DIR (anything else is refused)",
    )
    p.set_defaults(func=_run)
    return p
