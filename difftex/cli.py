"""The ``difftex`` command line (docs/DESIGN.md section 5).

Exit codes: 0 success, 2 bad input (one line naming the file and what to do), 1 internal error,
3 ``run --strict`` whose run warned (its outputs complete).
Subcommands beyond run/validate/plugins come from the ``difftex.commands`` entry-point group
(the simulator contributes ``simulate``), so the framework never imports the simulator.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
import traceback
import warnings
from importlib import metadata

from . import __version__
from .console import note, prefixed, progress_enabled, quiet, set_quiet
from .errors import DifftexError, cli_wording

COMMANDS_GROUP = "difftex.commands"
#: `run --strict`: the run is complete but warned (report.json's warnings)
EXIT_WARNINGS = 3
log = logging.getLogger("difftex")


def _cmd_run(args) -> int:
    from .api import run
    from .hooks import Progress, StopPoints

    # the test stop points (tests/test_interrupted_runs.py): a hook only when the variable is set
    stops = StopPoints.from_env()
    report = run(
        args.pipeline,
        capture=args.capture,
        out=args.out,
        overrides=args.set or [],
        corners=args.corners,
        preview=args.preview,
        report=not args.no_report,
        use_cache=not args.no_cache,
        overwrite=args.overwrite,
        debug=not args.no_debug,
        hooks=[stops] if stops else [],
        progress=Progress(enabled=progress_enabled()),
    )
    out = report["out"]
    metrics = report.get("metrics", {})
    summary = ", ".join(
        f"{k} {v:.3f}"
        for k, v in metrics.items()
        if v is not None
        and k in ("diffuse_mse", "texture_mse", "texture_mse_aligned", "corner_error_px")
    )
    frames = report["frames"]
    note(
        f"wrote {out} ({len(frames['used'])} of {frames['total']} frames used, "
        f"{report['seconds_total']:.1f} s{'; ' + summary if summary else ''})"
    )
    found = report.get("warnings", [])
    if found and args.strict:  # the outputs are complete: only the status says "do not trust"
        print(
            f"difftex: strict: {len(found)} warning{'s' if len(found) > 1 else ''} "
            f"({', '.join(dict.fromkeys(w['code'] for w in found))}): exit 3",
            file=sys.stderr,
        )
        return EXIT_WARNINGS
    return 0


def _cmd_validate(args) -> int:
    from .validate import validate_file

    kind = validate_file(args.file)
    if not quiet():  # a confirmation, not data: the exit status carries the answer
        print(f"{args.file}: valid {kind}")
    return 0


def _cmd_plugins(args) -> int:
    from .registry import default_registry

    registry = default_registry()
    for entry in registry.entries():
        cls = entry.cls
        ins = ", ".join(cls.inputs) or "-"
        outs = ", ".join(cls.outputs) or "-"
        print(f"{entry.name}  [{entry.source}]  {cls.summary}")
        print(f"    inputs: {ins}   outputs: {outs}")
        for p in cls.params:
            print(f"    {p.describe()}")
    for name, reason in sorted(registry.broken.items()):
        print(f"{name}  [failed to load: {reason}]")
    return 0


def build_parser(contributed: bool = True) -> argparse.ArgumentParser:
    """The ``difftex`` parser; ``contributed=False`` leaves out the subcommands of the
    ``difftex.commands`` entry points (their modules are not imported)."""
    parser = argparse.ArgumentParser(
        prog="difftex",
        description="Extract the specular-free diffuse texture of a flat "
        "material from many photos.",
    )
    parser.add_argument("--version", action="version", version=f"difftex {__version__}")
    _add_global_flags(parser, default=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "run",
        help="run a pipeline on a capture",
        description="Run PIPELINE on a capture directory (default: the built-in "
        "sample capture) and write texture.png, diffuse.png and "
        "report.json into OUT.",
    )
    p.add_argument("pipeline", help="pipeline YAML file, e.g. pipelines/default.yaml")
    p.add_argument("--capture", help="capture directory (capture.yaml), or a folder of photos")
    p.add_argument("--out", help="output directory (default: runs/<pipeline>-<time>)")
    p.add_argument(
        "--set",
        action="append",
        metavar="STAGE.PARAM=VALUE",
        help="override a stage parameter (repeatable); also seed=N",
    )
    p.add_argument(
        "--corners",
        metavar="X1,Y1,...,X4,Y4|FILE",
        help="the texture's corners in reference-image pixels (top-left, top-right, "
        "bottom-right, bottom-left; write --corners=-0.5,... for a leading "
        "minus) or a .yaml/.json file holding them (a report.json too): "
        "replaces the segment and fit stages",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace a previous run in OUT (otherwise refused)"
    )
    p.add_argument("--no-cache", action="store_true", help="recompute every stage")
    p.add_argument("--no-debug", action="store_true", help="skip OUT/debug pictures")
    p.add_argument("--no-report", action="store_true", help="skip OUT/report.html")
    p.add_argument(
        "--strict",
        action="store_true",
        help=f"exit {EXIT_WARNINGS} when the run warned (its outputs are written all the same)",
    )
    p.add_argument(
        "--preview",
        action="store_true",
        help="also write preview.png: the material rendered under a studio light "
        "by the installed previewer (the simulator's Mitsuba; slower)",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "validate",
        help="check a pipeline, scene, suite or capture file",
        description="Check FILE and report errors with line numbers.",
    )
    p.add_argument("file")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("plugins", help="list the installed stages and their parameters")
    p.set_defaults(func=_cmd_plugins)

    for ep in metadata.entry_points(group=COMMANDS_GROUP) if contributed else ():
        try:
            register = ep.load()
            register(sub)
        except Exception as exc:
            dist = getattr(ep.dist, "name", "an unknown distribution")
            warnings.warn(
                f"difftex: command {ep.name!r} from {dist} failed to load: {exc}",
                RuntimeWarning,
                stacklevel=2,
            )
    _flags_after_subcommands(parser)
    return parser


#: the global flags (--version stays before the subcommand only): option strings, help
GLOBAL_FLAGS = {
    "verbose": (("-v", "--verbose"), "debug log lines"),
    "quiet": (
        ("-q", "--quiet"),
        "errors only: no progress, info or warnings (a "
        "command's own data, e.g. plugins' list, still)",
    ),
}


def _first_word(argv: list[str]) -> str | None:
    """The first argument that is not a global flag (-v/-q): a subcommand, ``--version``,
    ``--help``, ...; None when there is none."""
    flags = {s for strings, _ in GLOBAL_FLAGS.values() for s in strings}
    return next((arg for arg in argv if arg not in flags), None)


def _version_only(argv: list[str]) -> bool:
    """True when argparse prints the version and exits before it reads a subcommand: the
    command line is ``--version``, with at most the global flags before it. The contributed
    subcommands then play no part, and :func:`main` does not load them (the simulator's
    imports numpy and OpenCV)."""
    return _first_word(argv) == "--version"


def _builtin_command(parser: argparse.ArgumentParser, argv: list[str]) -> bool:
    """True when the command line names one of ``parser``'s own subcommands (after at most the
    global flags): the contributed subcommands then play no part either, and :func:`main`
    does not load them (about 0.2 s of imports for ``difftex run``)."""
    choices = next(
        (a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {}
    )
    return _first_word(argv) in choices


def _add_global_flags(parser: argparse.ArgumentParser, default) -> None:
    """Add -v/-q to ``parser``, leaving out an option string it already defines (a
    contributed subcommand may have its own -v)."""
    for dest, (strings, help_text) in GLOBAL_FLAGS.items():
        free = [s for s in strings if s not in parser._option_string_actions]
        if free:
            parser.add_argument(
                *free, dest=dest, action="store_true", default=default, help=help_text
            )


def _flags_after_subcommands(parser: argparse.ArgumentParser) -> None:
    """Accept the global flags after any subcommand too (built-in, contributed, nested like
    ``cache clean``): the default SUPPRESS keeps a flag given before the subcommand from being
    reset by the subparser's own default."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in {id(p): p for p in action.choices.values()}.values():  # aliases once
                _add_global_flags(sub, default=argparse.SUPPRESS)
                _flags_after_subcommands(sub)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (it may be swapped, e.g. by tests)."""

    def emit(self, record):
        self.stream = sys.stderr
        super().emit(record)


class _OnePrefixFormatter(logging.Formatter):
    """Prefixes ``difftex:`` once: a message that already starts with it (the importer's
    summary, a contributed command's text) is not printed as ``difftex: difftex: ...``."""

    def format(self, record):
        return prefixed(super().format(record))


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """A Python warning as one log line (not logging.captureWarnings' two, with the source
    line): difftex's own as they are, a library's with its category and place."""
    text = " ".join(str(message).split())
    if not text.startswith("difftex: "):
        text = f"{category.__name__}: {text} ({os.path.basename(filename)}:{lineno})"
    logging.getLogger("py.warnings").warning("%s", text)


def _setup_logging(verbose: bool, quiet: bool):
    """Route difftex's log lines and Python warnings to stderr for one CLI call, one line each
    with one ``difftex:`` prefix; ``quiet`` (the switch in :mod:`difftex.console`) keeps errors
    only. Returns a function that undoes it, so in-process callers (tests, notebooks) get their
    logging back unchanged."""
    level = logging.DEBUG if verbose else logging.ERROR if quiet else logging.INFO
    handler = _StderrHandler()
    handler.setFormatter(_OnePrefixFormatter("%(message)s"))
    saved = []
    for name in ("difftex", "py.warnings"):
        logger = logging.getLogger(name)
        saved.append((logger, logger.handlers[:], logger.level, logger.propagate))
        logger.handlers[:] = [handler]
        logger.propagate = False
        logger.setLevel(level)
    was_quiet = set_quiet(quiet and not verbose)
    showwarning = warnings.showwarning
    warnings.showwarning = _show_warning

    def restore():
        warnings.showwarning = showwarning
        set_quiet(was_quiet)
        for logger, handlers, lvl, propagate in saved:
            logger.handlers[:] = handlers
            logger.setLevel(lvl)
            logger.propagate = propagate

    return restore


class _StdoutError(Exception):
    """Standard output could not be written (a full disk, /dev/full, a closed pipe)."""

    def __init__(self, exc: OSError):
        super().__init__(exc.strerror or str(exc))
        self.errno = exc.errno


class _GuardedStdout:
    """sys.stdout for one CLI call: a failed write or flush becomes :class:`_StdoutError`, so
    it is told apart from an OSError that is a bug."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as exc:
            raise _StdoutError(exc) from None

    def flush(self):
        try:
            self._stream.flush()
        except OSError as exc:
            raise _StdoutError(exc) from None

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _drop_stdout(stream) -> None:
    """Point stdout's descriptor at /dev/null, so the interpreter's last flush of what could
    not be written does not fail again at exit (and print a traceback)."""
    try:
        fd = stream.fileno()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(contributed=False)
    if not (_version_only(argv) or _builtin_command(parser, argv)):
        parser = build_parser(contributed=True)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    restore_logging = _setup_logging(getattr(args, "verbose", False), getattr(args, "quiet", False))
    stdout = sys.stdout
    if stdout is not None:
        sys.stdout = _GuardedStdout(stdout)
    try:
        with cli_wording():  # errors name the flags, not the API's keywords
            status = int(args.func(args) or 0)
        if sys.stdout is not None:
            sys.stdout.flush()  # here, not at exit, so that a failure is reported
        return status
    except _StdoutError as exc:
        _drop_stdout(stdout)
        if exc.errno == errno.EPIPE:  # the reader stopped reading (`difftex plugins | head`)
            return 0
        print(
            f"difftex: error: <stdout>: cannot write to the standard output ({exc}); free "
            f"some space or send the output elsewhere",
            file=sys.stderr,
        )
        return 2
    except DifftexError as exc:
        print(f"difftex: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("difftex: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug: say so, keep the traceback for the report
        print(f"difftex: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        if getattr(args, "verbose", False):
            traceback.print_exc()
        else:
            print(
                "difftex: run again with -v for the traceback, and please report it",
                file=sys.stderr,
            )
        return 1
    finally:
        if isinstance(sys.stdout, _GuardedStdout):
            sys.stdout = stdout
        restore_logging()


if __name__ == "__main__":
    sys.exit(main())
