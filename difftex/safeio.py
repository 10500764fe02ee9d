"""Bounded reads of files that a user or an attacker could replace.

Any path difftex reads may have been swapped for a FIFO (``open`` or ``read`` blocks forever), a
device such as ``/dev/zero`` (``read()`` never ends and exhausts memory), a directory, or a file
far larger than anything difftex writes. :func:`open_regular` and :func:`read_regular` refuse all
of these *before* reading a byte: the path is opened with ``O_NONBLOCK`` (so a FIFO cannot block
the open), the opened descriptor is ``fstat``-ed (so a swap between check and open does not
matter), anything but a regular file is refused, and so is a size above the caller's limit. A
file that grows after the check is still read only up to the limit.

Every refusal is one :class:`UnsafeFileError` naming the path and the reason. It is a
:class:`~difftex.errors.DifftexError` (one line, exit code 2) so a caller may let it through;
callers with their own error class (``YamlError``, ``FrameError``) or their own policy (the stage
cache treats it as a miss) catch it and use ``exc.reason``.

Usage::

    raw = read_regular(path, 64 * 2**20, what="cache entry")
    with open_regular(path, limit_bytes) as f:   # a binary file object
        header = f.read(16)
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO

from .errors import DifftexError

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISLNK, "a symbolic link"),
)


class UnsafeFileError(DifftexError):
    """A file that cannot be read safely: missing, unreadable, not a regular file, or too large.

    ``reason`` is the short cause ("is a FIFO (named pipe)", "is too large ...") without the path,
    for callers that re-raise it as their own error class."""

    def __init__(self, reason: str, path: str | Path, what: str = "file", fix: str | None = None):
        super().__init__(
            f"cannot read this {what}: {reason}",
            path,
            fix=fix or f"replace it with a regular {what}",
        )
        self.reason = reason
        self.what = what


def _kind(mode: int) -> str:
    """What a non-regular file is, in words."""
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _check(info: os.stat_result, path: Path, limit_bytes: int, what: str) -> None:
    if not stat.S_ISREG(info.st_mode):
        raise UnsafeFileError(f"is {_kind(info.st_mode)}, not a regular file", path, what)
    if info.st_size > limit_bytes:
        raise UnsafeFileError(
            f"is too large ({info.st_size} bytes, the limit is {limit_bytes})",
            path,
            what,
            fix=f"keep it under {limit_bytes} bytes",
        )


def open_regular(
    path: str | Path, limit_bytes: int, what: str = "file", *, follow_symlinks: bool = True
) -> BinaryIO:
    """Open ``path`` for binary reading if it is a regular file of at most ``limit_bytes``.

    A symbolic link is followed (and its target checked) unless ``follow_symlinks`` is False,
    in which case it is refused (``O_NOFOLLOW``). Raises :class:`UnsafeFileError`; the caller
    closes the returned file (use it as a context manager). Reading it past ``limit_bytes``
    is the caller's responsibility: :func:`read_regular` does it for whole-file reads."""
    path = Path(path)
    try:
        # stat first, so a device is never even opened (opening some has side effects)
        _check(os.stat(path) if follow_symlinks else os.lstat(path), path, limit_bytes, what)
        flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
        if not follow_symlinks:
            flags |= os.O_NOFOLLOW
        fd = os.open(path, flags)
    except UnsafeFileError:
        raise
    except FileNotFoundError:
        raise UnsafeFileError("does not exist", path, what, fix="check the path") from None
    except PermissionError:
        raise UnsafeFileError(
            "permission denied", path, what, fix="check the file's permissions"
        ) from None
    except OSError as exc:
        reason = {
            errno.ELOOP: "is a symbolic link",
            errno.ENXIO: "is a socket",
            errno.ENOTDIR: "a parent of it is not a directory",
        }.get(exc.errno, exc.strerror or str(exc))
        raise UnsafeFileError(reason, path, what, fix="check the path") from None
    except ValueError as exc:  # a NUL byte in the path
        raise UnsafeFileError(str(exc), path, what, fix="check the path") from None
    try:
        _check(os.fstat(fd), path, limit_bytes, what)  # the file actually opened
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(
    path: str | Path, limit_bytes: int, what: str = "file", *, follow_symlinks: bool = True
) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit_bytes``; never reads more than
    ``limit_bytes + 1`` bytes, even from a file that grows meanwhile. Raises
    :class:`UnsafeFileError`."""
    with open_regular(path, limit_bytes, what, follow_symlinks=follow_symlinks) as f:
        try:
            raw = f.read(limit_bytes + 1)
        except OSError as exc:
            raise UnsafeFileError(f"read failed: {exc.strerror or exc}", path, what) from None
    if len(raw) > limit_bytes:
        raise UnsafeFileError(
            f"grew past the limit of {limit_bytes} bytes while being read",
            path,
            what,
            fix=f"keep it under {limit_bytes} bytes",
        )
    return raw
