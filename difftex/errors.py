"""Typed errors.

Every error a user can cause is a :class:`DifftexError`: it carries the file it is about and
what to do, and the CLI turns it into one line and exit code 2. Anything else is a bug (exit 1).
"""

from __future__ import annotations

import contextlib
import contextvars
from pathlib import Path

#: who words the errors being raised: "api" (keyword arguments, the default) or "cli" (flags)
_WORDING = contextvars.ContextVar("difftex_error_wording", default="api")


def wording() -> str:
    """The wording in force: ``"cli"`` inside :func:`cli_wording`, else ``"api"``."""
    return _WORDING.get()


@contextlib.contextmanager
def cli_wording():
    """While the CLI runs a command: API functions leave errors naming flags as they are."""
    token = _WORDING.set("cli")
    try:
        yield
    finally:
        _WORDING.reset(token)


class DifftexError(Exception):
    """Bad input: a file, a parameter or a capture that difftex cannot work with.

    ``path`` names the file, ``line``/``column`` (1-based) the place in it, ``fix`` what to do.
    """

    def __init__(
        self,
        message: str,
        path: str | Path | None = None,
        line: int | None = None,
        column: int | None = None,
        fix: str | None = None,
    ):
        super().__init__(message)
        self.message = message
        self.path = str(path) if path is not None else None
        self.line = line
        self.column = column
        self.fix = fix

    def where(self) -> str:
        if self.path is None:
            return ""
        loc = self.path
        if self.line is not None:
            loc += f":{self.line}"
            if self.column is not None:
                loc += f":{self.column}"
        return loc

    def reword(self, replace) -> DifftexError:
        """Apply ``replace`` (str -> str) to the message, the fix and a ``path`` that names an
        option rather than a file (``--set x=1``); returns self. The API uses it to name its
        keyword arguments where the CLI names flags (:func:`difftex.api.api_wording`)."""
        self.message = replace(self.message)
        if self.fix:
            self.fix = replace(self.fix)
        if self.path and self.path.startswith("--"):
            self.path = replace(self.path)
        self.args = (self.message,)
        return self

    def __str__(self) -> str:
        text = self.message
        where = self.where()
        if where:
            text = f"{where}: {text}"
        if self.fix:
            text = f"{text}; {self.fix}"
        return " ".join(text.split())  # always one line


class YamlError(DifftexError):
    """A YAML file that is not valid YAML or does not match its schema."""


class PipelineError(DifftexError):
    """A pipeline file or override that cannot be run."""


class PluginError(DifftexError):
    """A stage plugin that is unknown, duplicated or broken."""


class CaptureError(DifftexError):
    """A capture directory that is missing, malformed or has an unusable reference frame."""


class FrameError(CaptureError):
    """One frame that cannot be used (corrupt, truncated, wrong size)."""


class StageError(DifftexError):
    """A stage that cannot produce its output from this input (too few features, all frames
    rejected, ...). The message says which parameter to relax."""


class OutputError(DifftexError):
    """An output directory that cannot be written safely."""
