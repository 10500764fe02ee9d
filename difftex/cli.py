"""The ``difftex`` command line (docs/DESIGN.md section 5).

Exit codes: 0 success, 2 bad input (one line naming the file and what to do), 1 internal error.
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
from .errors import DifftexError

COMMANDS_GROUP = "difftex.commands"
log = logging.getLogger("difftex")


def _cmd_run(args) -> int:
    from .api import run
    from .hooks import StopPoints
    # the test stop points (tests/test_interrupted_runs.py): a hook only when the variable is set
    stops = StopPoints.from_env()
    report = run(args.pipeline, capture=args.capture, out=args.out, overrides=args.set or [],
                 corners=args.corners,
                 use_cache=not args.no_cache, overwrite=args.overwrite, debug=not args.no_debug,
                 hooks=[stops] if stops else [])
    out = report["out"]
    metrics = report.get("metrics", {})
    summary = ", ".join(f"{k} {v:.3f}" for k, v in metrics.items()
                        if v is not None and k in ("diffuse_mse", "texture_mse",
                                                   "texture_mse_aligned", "corner_error_px"))
    frames = report["frames"]
    print(f"difftex: wrote {out} ({len(frames['used'])} of {frames['total']} frames used, "
          f"{report['seconds_total']:.1f} s{'; ' + summary if summary else ''})")
    return 0


def _cmd_validate(args) -> int:
    from .validate import validate_file
    kind = validate_file(args.file)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="difftex", description="Extract the specular-free diffuse texture of a flat "
                                    "material from many photos.")
    parser.add_argument("--version", action="version", version=f"difftex {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug log lines")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run a pipeline on a capture",
                       description="Run PIPELINE on a capture directory (default: the built-in "
                                   "sample capture) and write texture.png, diffuse.png and "
                                   "report.json into OUT.")
    p.add_argument("pipeline", help="pipeline YAML file, e.g. pipelines/default.yaml")
    p.add_argument("--capture", help="capture directory (capture.yaml), or a folder of photos")
    p.add_argument("--out", help="output directory (default: runs/<pipeline>-<time>)")
    p.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE",
                   help="override a stage parameter (repeatable); also seed=N")
    p.add_argument("--corners", metavar="X1,Y1,...,X4,Y4|FILE",
                   help="the texture's corners in reference-image pixels (top-left, top-right, "
                        "bottom-right, bottom-left; write --corners=-0.5,... for a leading "
                        "minus) or a .yaml/.json file holding them (a report.json too): "
                        "replaces the segment and fit stages")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a previous run in OUT (otherwise refused)")
    p.add_argument("--no-cache", action="store_true", help="recompute every stage")
    p.add_argument("--no-debug", action="store_true", help="skip OUT/debug pictures")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("validate", help="check a pipeline, scene, suite or capture file",
                       description="Check FILE and report errors with line numbers.")
    p.add_argument("file")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("plugins", help="list the installed stages and their parameters")
    p.set_defaults(func=_cmd_plugins)

    for ep in metadata.entry_points(group=COMMANDS_GROUP):
        try:
            register = ep.load()
            register(sub)
        except Exception as exc:
            dist = getattr(ep.dist, "name", "an unknown distribution")
            warnings.warn(f"difftex: command {ep.name!r} from {dist} failed to load: {exc}",
                          RuntimeWarning, stacklevel=2)
    return parser


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (it may be swapped, e.g. by tests)."""

    def emit(self, record):
        self.stream = sys.stderr
        super().emit(record)


def _setup_logging(verbose: bool, quiet: bool):
    """Route difftex's log lines to stderr for one CLI call; returns a function that undoes it,
    so in-process callers (tests, notebooks) get their logging back unchanged."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("difftex: %(message)s"))
    saved = []
    for name in ("difftex", "py.warnings"):
        logger = logging.getLogger(name)
        saved.append((logger, logger.handlers[:], logger.level, logger.propagate))
        logger.handlers[:] = [handler]
        logger.propagate = False
    logging.getLogger("difftex").setLevel(level)
    logging.captureWarnings(True)

    def restore():
        logging.captureWarnings(False)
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
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    restore_logging = _setup_logging(getattr(args, "verbose", False),
                                     getattr(args, "quiet", False))
    stdout = sys.stdout
    if stdout is not None:
        sys.stdout = _GuardedStdout(stdout)
    try:
        status = int(args.func(args) or 0)
        if sys.stdout is not None:
            sys.stdout.flush()  # here, not at exit, so that a failure is reported
        return status
    except _StdoutError as exc:
        _drop_stdout(stdout)
        if exc.errno == errno.EPIPE:  # the reader stopped reading (`difftex plugins | head`)
            return 0
        print(f"difftex: error: <stdout>: cannot write to the standard output ({exc}); free "
              f"some space or send the output elsewhere", file=sys.stderr)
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
            print("difftex: run again with -v for the traceback, and please report it",
                  file=sys.stderr)
        return 1
    finally:
        if isinstance(sys.stdout, _GuardedStdout):
            sys.stdout = stdout
        restore_logging()


if __name__ == "__main__":
    sys.exit(main())
