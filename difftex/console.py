"""The one switch for what difftex's commands print besides errors (docs/DESIGN.md section 5).

``-q`` turns it on for one CLI call (:func:`difftex.cli.main`): no progress (bars or lines), no
info or summary lines (``difftex: wrote OUT ...``), no warnings. Errors are always printed, and
so is the data a command exists to print (``plugins``' listing, ``bench --compare``'s table,
``cache info``), which is not a message. Subcommands, including those contributed through the
``difftex.commands`` entry points, ask this module rather than reading ``args.quiet``, so that
logging, progress and summary lines follow the same switch; the CLI also lowers the ``difftex``
logger to errors only while it is on.

Every console line difftex writes carries exactly one ``difftex:`` prefix: :func:`prefixed` is
used by both :func:`note` and the CLI's log formatter, so a message that already names difftex
is not prefixed twice.
"""

from __future__ import annotations

import sys

PREFIX = "difftex: "
_quiet = False


def quiet() -> bool:
    """True while ``-q`` is in force."""
    return _quiet


def set_quiet(value: bool) -> bool:
    """Turn the switch on or off; returns the previous value so a caller can restore it."""
    global _quiet
    previous, _quiet = _quiet, bool(value)
    return previous


def prefixed(text: str) -> str:
    """``text`` with exactly one leading ``difftex: `` (a message may already carry one)."""
    while text.startswith(PREFIX):
        text = text[len(PREFIX) :]
    return PREFIX + text


def note(text: str, file=None) -> None:
    """A summary or info line for the user (stdout by default), dropped under ``-q``."""
    if not _quiet:
        print(prefixed(text), file=file if file is not None else sys.stdout)


def progress_enabled() -> bool | None:
    """For ``Progress(enabled=...)`` and ``run_suite(progress=...)``: False under ``-q``, else
    None (bars when the stream is a terminal, log lines otherwise)."""
    return False if _quiet else None
