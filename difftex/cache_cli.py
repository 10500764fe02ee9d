"""``difftex cache info|clean``: see and empty difftex's cache folder.

The cache (:func:`difftex.cache.default_cache_dir`) grows with every new stage parameter,
capture and simulated scene and is never pruned by a run, so it needs a command. Its layout,
one kind per top-level folder:

=============== ==========================================================================
``stages/``     stage outputs, ``stages/<2 hex>/<key>/`` (:mod:`difftex.cache`)
``imports/``    photo folders and videos that ``run --capture`` imported, ``<key>/`` and
                ``<key>.json`` (:mod:`difftex.importer.implicit`)
``captures/``   simulated captures, ``<scene>-<digest>/`` (``simulate``, ``bench``, the sample)
``pocl/``       PoCL's compiled OpenCL kernels (:func:`difftex.opencl.configure_pocl_cache`)
``thirdparty/`` Dr.Jit, pytools, pyopencl and matplotlib caches (:mod:`difftex.thirdparty`)
=============== ==========================================================================

``clean`` removes entries only (never the kind folders, which a running process may be about
to create an entry in), and is safe beside running processes:

* a folder whose name starts with a dot is an entry being built (``mkdtemp`` then a rename)
  and is left alone unless it is older than :data:`STALE_SECONDS` (a killed run's leftovers);
* an import or capture that a process is using is skipped: ``difftex run`` holds a shared
  ``flock`` on the capture folder it resolved (:func:`hold_entry`) and ``clean`` takes an
  exclusive one without waiting before it renames the entry away;
* a stage entry is read in a moment and verified before use, so one removed while a run reads
  it is a cache miss for that run (recomputed), never a wrong result;
* nothing is followed through a symbolic link: a link in the cache is removed as a link, a kind
  folder that is a link is skipped, and a root holding anything but the kind folders is refused
  (exit 2), so a ``DIFFTEX_CACHE_DIR`` pointed at a home or project folder deletes nothing.
"""

from __future__ import annotations

import argparse
import fcntl
import logging
import math
import os
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import DifftexError

log = logging.getLogger("difftex")

#: kind -> (folder, what it holds); the order is the order of ``info``
KINDS = {
    "stages": ("stages", "stage outputs (difftex run)"),
    "imports": ("imports", "photo folders and videos imported by run --capture"),
    "captures": ("captures", "simulated captures (simulate, bench, the built-in sample)"),
    "pocl": ("pocl", "PoCL's compiled OpenCL kernels"),
    "thirdparty": ("thirdparty", "Dr.Jit, pytools, pyopencl and matplotlib caches"),
}
#: an entry still being built (a hidden temporary folder) is left alone until this old
STALE_SECONDS = 24 * 3600
_HELD: dict[str, int] = {}


class CacheError(DifftexError):
    """A cache root that ``clean`` will not touch, or a bad option."""


@dataclass
class Entry:
    path: Path
    kind: str
    size: int
    mtime: float
    building: bool = False  # a hidden temporary folder
    companions: list[Path] = field(default_factory=list)  # removed with it (imports' .json)


def hold_entry(path: str | Path) -> None:
    """Keep a shared ``flock`` on a cache folder (an import or a capture) for the rest of the
    process, so that ``difftex cache clean`` skips it while this process reads its frames.

    Best effort: a folder that cannot be opened or locked is simply not protected."""
    path = Path(path)
    key = str(path)
    if key in _HELD:
        return
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)  # waits only while a cleaner renames this entry away
    except OSError:
        os.close(fd)
        return
    _HELD[key] = fd


def in_cache(path: str | Path, root: str | Path | None = None) -> bool:
    """True if ``path`` lies inside the cache root (both resolved)."""
    from .cache import default_cache_dir  # not at the top: difftex.cache imports numpy

    root = Path(root) if root is not None else default_cache_dir()
    try:
        return Path(path).resolve().is_relative_to(root.resolve())
    except OSError:
        return False


def _tree_size(path: Path) -> int:
    """Bytes under ``path`` (its own size for a file or a link), no link followed."""
    try:
        st = os.lstat(path)
    except OSError:
        return 0
    if not stat.S_ISDIR(st.st_mode):
        return st.st_size
    total = 0
    try:
        with os.scandir(path) as it:
            for item in it:
                total += _tree_size(Path(item.path))
    except OSError:
        pass
    return total


def check_root(root: Path) -> None:
    """Refuse a root that is not a folder, or holds anything but difftex's kind folders."""
    try:
        st = os.stat(root)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise CacheError(
            f"cannot read the cache folder ({exc.strerror})",
            root,
            fix="set DIFFTEX_CACHE_DIR to difftex's cache folder",
        ) from None
    if not stat.S_ISDIR(st.st_mode):
        raise CacheError(
            "the cache folder is not a folder",
            root,
            fix="set DIFFTEX_CACHE_DIR to difftex's cache folder",
        )
    known = {folder for folder, _ in KINDS.values()}
    foreign = sorted(name for name in os.listdir(root) if name not in known)
    if foreign:
        shown = ", ".join(foreign[:3]) + (
            f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        )
        raise CacheError(
            f"this does not look like a difftex cache (it holds {shown}); nothing was removed",
            root,
            fix="set DIFFTEX_CACHE_DIR to difftex's own cache folder, which holds "
            "only " + ", ".join(sorted(known)),
        )


def _children(folder: Path) -> list[os.DirEntry]:
    try:
        with os.scandir(folder) as it:
            return sorted(it, key=lambda e: e.name)
    except (FileNotFoundError, NotADirectoryError):
        return []


def _entry(item: os.DirEntry, kind: str) -> Entry:
    path = Path(item.path)
    try:
        mtime = item.stat(follow_symlinks=False).st_mtime
    except OSError:
        mtime = 0.0
    return Entry(path, kind, _tree_size(path), mtime, building=item.name.startswith("."))


def scan(root: Path, kinds=None) -> tuple[dict[str, list[Entry]], list[str]]:
    """The entries of each kind (all kinds by default) and notes about what was not looked in."""
    entries: dict[str, list[Entry]] = {}
    notes = []
    for kind, (folder, _) in KINDS.items():
        if kinds and kind not in kinds:
            continue
        base = root / folder
        found: list[Entry] = []
        entries[kind] = found
        if base.is_symlink():
            notes.append(f"{base} is a symbolic link: not followed, left alone")
            continue
        if kind == "stages":  # stages/<2 hex>/<key>
            for shard in _children(base):
                if shard.is_dir(follow_symlinks=False):
                    found += [_entry(item, kind) for item in _children(Path(shard.path))]
                else:
                    found.append(_entry(shard, kind))
        elif kind == "thirdparty":  # thirdparty/<library>/<its files>
            for lib in _children(base):
                if lib.is_dir(follow_symlinks=False):
                    found += [_entry(item, kind) for item in _children(Path(lib.path))]
                else:
                    found.append(_entry(lib, kind))
        elif kind == "imports":  # <key>/ with its record <key>.json beside it
            items = _children(base)
            names = {item.name for item in items}
            for item in items:
                if item.name.endswith(".json") and item.name[:-5] in names:
                    continue
                entry = _entry(item, kind)
                record = base / f"{item.name}.json"
                if item.is_dir(follow_symlinks=False) and record.name in names:
                    entry.companions.append(record)
                    entry.size += _tree_size(record)
                found.append(entry)
        else:
            found += [_entry(item, kind) for item in _children(base)]
    return entries, notes


def remove_entry(entry: Entry) -> bool:
    """Remove one entry unless a process holds it; True if removed. A folder is locked
    (exclusively, without waiting), renamed away and then deleted, so no reader ever sees half
    of it; a file or link is unlinked, never followed."""
    path = entry.path
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISDIR(st.st_mode):
        os.unlink(path)
        return True
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_NOFOLLOW", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # in use by a running process
        doomed = Path(tempfile.mkdtemp(prefix=".discard.", dir=path.parent))
        os.rename(path, doomed / "entry")
    finally:
        os.close(fd)
    for companion in entry.companions:
        try:
            os.unlink(companion)
        except FileNotFoundError:
            pass
    shutil.rmtree(doomed, ignore_errors=True)
    return True


def human(size: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} TB"  # pragma: no cover


def _days(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0 <= value <= 100000):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of days (0 to 100000)")
    return value


def _cmd_info(args) -> int:
    from .cache import default_cache_dir

    root = default_cache_dir()
    entries, notes = scan(root)
    total = sum(e.size for found in entries.values() for e in found)
    count = sum(len(found) for found in entries.values())
    where = "" if root.is_dir() else " (does not exist yet)"
    print(f"difftex cache at {root}{where}: {human(total)} in {count} entries")
    for kind, found in entries.items():
        building = sum(e.building for e in found)
        extra = f", {building} being built or left by a killed run" if building else ""
        print(
            f"  {kind:<11}{human(sum(e.size for e in found)):>10}  {len(found):>6} entries  "
            f"{KINDS[kind][1]}{extra}"
        )
    for note in notes:
        print(f"  note: {note}")
    print("clean it with 'difftex cache clean' (--dry-run to see what would go)")
    return 0


def _cmd_clean(args) -> int:
    from .cache import default_cache_dir

    root = default_cache_dir()
    check_root(root)
    kinds = args.cache_kind or list(KINDS)
    entries, notes = scan(root, kinds)
    now = time.time()
    cutoff = None if args.cache_older_than is None else now - args.cache_older_than * 86400
    removed = skipped = freed = 0
    for found in entries.values():
        for entry in found:
            if entry.building and now - entry.mtime < STALE_SECONDS:
                continue  # being built by a running process
            if cutoff is not None and entry.mtime > cutoff:
                continue
            if args.cache_dry_run:
                print(f"would remove {entry.path} ({human(entry.size)})")
                removed += 1
                freed += entry.size
                continue
            try:
                done = remove_entry(entry)
            except OSError as exc:
                log.warning("cannot remove %s (%s)", entry.path, exc.strerror or exc)
                skipped += 1
                continue
            if done:
                removed += 1
                freed += entry.size
            elif entry.path.exists():
                skipped += 1
    if not getattr(args, "quiet", False):
        verb = "would remove" if args.cache_dry_run else "removed"
        busy = f"; {skipped} in use or not removable, kept" if skipped else ""
        print(
            f"difftex: {verb} {removed} entries ({human(freed)}) from {root} "
            f"[{', '.join(kinds)}]{busy}"
        )
        for note in notes:
            print(f"difftex: note: {note}")
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``cache`` (``info``, ``clean``) to difftex's subcommands (entry point
    ``difftex.commands``)."""
    p = subparsers.add_parser(
        "cache",
        help="show or empty difftex's cache folder",
        description="Show the size of difftex's cache ($DIFFTEX_CACHE_DIR, else "
        "$XDG_CACHE_HOME/difftex, else ~/.cache/difftex) per kind, or remove its "
        "entries. Safe while runs use the cache: entries in use are kept.",
    )
    sub = p.add_subparsers(dest="cache_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="the cache's folder, size and entries per kind")
    info.set_defaults(func=_cmd_info)
    clean = sub.add_parser("clean", help="remove cache entries (all by default)")
    clean.add_argument(
        "--kind",
        dest="cache_kind",
        action="append",
        choices=list(KINDS),
        help="only this kind (repeatable; default: every kind)",
    )
    clean.add_argument(
        "--older-than",
        dest="cache_older_than",
        type=_days,
        metavar="DAYS",
        help="only entries written more than DAYS days ago (may be fractional)",
    )
    clean.add_argument(
        "--dry-run",
        dest="cache_dry_run",
        action="store_true",
        help="list what would be removed, remove nothing",
    )
    clean.set_defaults(func=_cmd_clean)
    return p
