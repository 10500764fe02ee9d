"""The Python API, mirroring the CLI (for notebooks and scripts)."""
from __future__ import annotations

import logging
from importlib import metadata
from pathlib import Path

from .capture import Capture, open_capture
from .errors import CaptureError
from .pipeline import load_pipeline
from .registry import Registry
from .hooks import Progress
from .runner import default_out_dir, run_pipeline

log = logging.getLogger("difftex")
CAPTURES_GROUP = "difftex.captures"


def builtin_capture(name: str = "sample") -> Path:
    """The directory of a built-in capture (the simulator's sample, made once and cached)."""
    for ep in metadata.entry_points(group=CAPTURES_GROUP):
        if ep.name == name:
            try:
                make = ep.load()
            except Exception as exc:
                raise CaptureError(f"the built-in capture {name!r} cannot be loaded ({exc})",
                                   fix="reinstall difftex, or pass --capture DIR") from None
            return Path(make())
    raise CaptureError(f"no built-in capture named {name!r} is installed",
                       fix="pass --capture DIR")


def resolve_capture(capture: str | Path | None) -> Capture:
    """A capture directory, or the built-in sample when ``capture`` is None."""
    if capture is None:
        path = builtin_capture()
        log.info("using the built-in sample capture at %s", path)
        from .cache_cli import hold_entry
        hold_entry(path)
        return open_capture(path)
    from .cache_cli import hold_entry, in_cache
    from .importer import capture_source
    path = capture_source(capture)  # a photo folder or a video: an implicit `difftex import`
    if path != Path(capture):
        log.info("imported %s as %s", capture, path)
    if in_cache(path):
        hold_entry(path)  # `difftex cache clean` leaves it alone while this process reads it
    return open_capture(path)


def run(pipeline, capture=None, out=None, overrides=(), *, registry: Registry | None = None,
        use_cache: bool = True, cache_dir=None, overwrite: bool = False, debug: bool = True,
        progress: Progress | None = None, hooks=(), corners=None) -> dict:
    """Run a pipeline file on a capture directory; returns the report (also in OUT).

    ``progress``: the progress hook (default: bars on a terminal, else log lines); ``hooks``:
    more :mod:`difftex.hooks` hooks, called after it; ``corners``: the texture's corners (8
    numbers, or ``--corners`` text or file) in place of the segment and fit stages
    (:func:`difftex.pipeline.use_corners`)."""
    spec = load_pipeline(pipeline, registry=registry, overrides=list(overrides),
                         corners=corners)
    cap = resolve_capture(capture)
    out_path = Path(out) if out is not None else default_out_dir(spec)
    report = run_pipeline(spec, cap, out_path, use_cache=use_cache, cache_dir=cache_dir,
                          overwrite=overwrite, debug=debug, progress=progress or Progress(),
                          hooks=list(hooks))
    report["out"] = str(out_path)
    return report
