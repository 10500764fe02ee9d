"""The Python API, mirroring the CLI (for notebooks and scripts).

Its errors name its keyword arguments (``overwrite=True``, ``out=...``), not the CLI's flags:
the modules below word their errors for the CLI, and :func:`api_wording` rewrites the flags it
knows (:data:`API_ARGUMENTS`) as the error leaves an API function, unless the CLI is calling
(:func:`difftex.errors.cli_wording`). One message, two wordings, no copies.
"""

from __future__ import annotations

import functools
import logging
import re
from importlib import metadata
from pathlib import Path

from .capture import Capture, open_capture
from .errors import CaptureError, DifftexError, wording
from .hooks import Progress
from .pipeline import load_pipeline
from .registry import Registry
from .report_html import HtmlReport
from .runner import default_out_dir, run_pipeline

log = logging.getLogger("difftex")
CAPTURES_GROUP = "difftex.captures"

#: CLI flag -> the API's keyword: a switch's text as it is, a valued flag's name (gets =VALUE)
API_ARGUMENTS = {
    "--overwrite": "overwrite=True",
    "--no-cache": "use_cache=False",
    "--no-debug": "debug=False",
    "--capture": "capture",
    "--out": "out",
    "--set": "overrides",
    "--corners": "corners",
}
# a known flag (not inside a longer one), then a metavar (DIR) or, for --set, a KEY=VALUE
_FLAG = re.compile(
    r"(?<![\w-])("
    + "|".join(sorted(map(re.escape, API_ARGUMENTS), key=len, reverse=True))
    + r")(?![\w-])(?:[ =]([^\s'\",;()]+=[^\s'\",;()]*|[A-Z][A-Z0-9_]*\b))?"
)
# a whole CLI command quoted in a message ('difftex import SOURCE --out OUT') stays as it is
_QUOTED_COMMAND = re.compile(r"('difftex [^']*')")


def _keyword(match: re.Match) -> str:
    flag, value = match.group(1), match.group(2)
    keyword = API_ARGUMENTS[flag]
    if "=" in keyword:  # a switch
        return keyword if value is None else f"{keyword} {value}"
    if flag == "--set":
        return f"overrides=[{value!r}]" if value else "overrides=[...]"
    return f"{keyword}={value or '...'}"


def api_wording(text: str) -> str:
    """``text`` with the CLI flags of :data:`API_ARGUMENTS` written as the API's keyword
    arguments: "pass --overwrite" -> "pass overwrite=True", "--capture DIR" -> "capture=DIR",
    "--set seed=N" -> "overrides=['seed=N']". Idempotent (no flag is left to rewrite)."""
    whole = re.fullmatch(r"--set (.*)", text, re.S)  # an override named as an error's place
    if whole:
        return f"overrides=[{whole.group(1)!r}]"
    parts = _QUOTED_COMMAND.split(text)
    return "".join(part if i % 2 else _FLAG.sub(_keyword, part) for i, part in enumerate(parts))


def _api_errors(func):
    """Decorate an API function: a :class:`DifftexError` leaving it names API arguments,
    except under the CLI, which keeps its flags."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except DifftexError as exc:
            if wording() == "api":
                exc.reword(api_wording)
            raise

    return wrapper


@_api_errors
def builtin_capture(name: str = "sample") -> Path:
    """The directory of a built-in capture (the simulator's sample, made once and cached)."""
    for ep in metadata.entry_points(group=CAPTURES_GROUP):
        if ep.name == name:
            try:
                make = ep.load()
            except Exception as exc:
                raise CaptureError(
                    f"the built-in capture {name!r} cannot be loaded ({exc})",
                    fix="reinstall difftex, or pass --capture DIR",
                ) from None
            return Path(make())
    raise CaptureError(f"no built-in capture named {name!r} is installed", fix="pass --capture DIR")


@_api_errors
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


@_api_errors
def run(
    pipeline,
    capture=None,
    out=None,
    overrides=(),
    *,
    registry: Registry | None = None,
    use_cache: bool = True,
    cache_dir=None,
    overwrite: bool = False,
    debug: bool = True,
    progress: Progress | None = None,
    hooks=(),
    corners=None,
    preview: bool = False,
    report: bool = True,
) -> dict:
    """Run a pipeline file on a capture directory; returns the report (also in OUT).

    ``progress``: the progress hook (default: bars on a terminal, else log lines); ``hooks``:
    more :mod:`difftex.hooks` hooks, called after it; ``corners``: the texture's corners (8
    numbers, or ``--corners`` text or file) in place of the segment and fit stages
    (:func:`difftex.pipeline.use_corners`); ``preview``: also render preview.png with the
    installed previewer (refused before the run when none is); ``report``: write
    OUT/report.html (:mod:`difftex.report_html`). The report's ``warnings`` list what the run
    warned about (:mod:`difftex.run_warnings`)."""
    from .products import load_previewer

    previewer = load_previewer() if preview else None
    spec = load_pipeline(pipeline, registry=registry, overrides=list(overrides), corners=corners)
    cap = resolve_capture(capture)
    out_path = Path(out) if out is not None else default_out_dir(spec)
    result = run_pipeline(
        spec,
        cap,
        out_path,
        use_cache=use_cache,
        cache_dir=cache_dir,
        overwrite=overwrite,
        debug=debug,
        progress=progress or Progress(),
        hooks=[*hooks, *([HtmlReport()] if report else [])],
        previewer=previewer,
    )
    result["out"] = str(out_path)
    return result
