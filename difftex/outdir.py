"""The run output directory (docs/DESIGN.md section 3): never mixed, and difftex never removes
or overwrites a file it did not write.

Policy:
- OUT may be absent, empty, or hold a previous difftex run whose *record* lists every file in
  it, with its size and SHA-256: the complete run's ``report.json`` (key ``outputs``), or, for a
  run killed while it moved its files in, the commit journal ``OUT/.difftex-commit.json``.
  Anything else (a file no record lists, a file changed since difftex wrote it, a folder or link
  where difftex writes a file, a report.json without a record) is refused before anything in
  OUT is touched.
- A previous run is replaced only with ``overwrite=True`` (``--overwrite``): exactly the files
  its record lists, checked again just before, and only once the new run is fully staged.
- A run claims OUT by holding an exclusive ``flock`` on ``OUT/.difftex-lock`` (holding its pid,
  for messages); a second run into the same OUT is refused while the first is alive; the
  kernel releases the lock of a killed run, so its leftover file is simply locked again.
  (Without ``fcntl``: the file is created with O_EXCL, and a dead pid's file taken over.)
- Everything is written into ``OUT/.difftex-staging/`` first. A killed run's leftover staging
  folder is removed only when it holds nothing but the names difftex writes there. On success
  the journal (old and new files) is written, the old run's ``report.json`` removed (so OUT is
  visibly incomplete), its files replaced or removed, the new files renamed into place,
  ``report.json`` last, then the journal removed: a directory with ``report.json`` is always a
  complete, consistent run.
- Any OSError while claiming, staging or committing is an :class:`OutputError` (exit 2) that
  names the path; before the commit starts, the previous run is untouched.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import re
import shutil
import socket
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: the O_EXCL lock file with a pid
    fcntl = None

from .errors import OutputError
from .imageio import encode_image, write_atomic

log = logging.getLogger("difftex")

LOCK = ".difftex-lock"
STAGING = ".difftex-staging"
JOURNAL = ".difftex-commit.json"
MANIFEST_KEY = "outputs"  # report.json: relative path -> {"size", "sha256"} of every file written
#: every file a run may write in OUT itself (report.json last): the products
#: (difftex.products: pictures, texture.exr, material.gltf, preview.png) and report.html
RUN_FILES = (
    "texture.png",
    "diffuse.png",
    "confidence.png",
    "texture.exr",
    "material.gltf",
    "texture_tileable.png",
    "roughness.png",
    "preview.png",
    "report.html",
    "report.json",
)
RUN_DIRS = ("debug",)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class OutputDir:
    """Claim, stage and commit one run's outputs."""

    def __init__(
        self, out: str | Path, *, overwrite: bool = False, forbidden_inside: Path | None = None
    ):
        self.path = Path(out)
        self.overwrite = overwrite
        self._claimed = False
        self._made_staging = False
        self._lock_fd: int | None = None
        self._written: dict[str, tuple[int, str]] = {}  # staged path -> (size, sha256)
        if forbidden_inside is not None:
            with self._os_errors("cannot use the output directory"):
                inner = self.path.resolve()
                outer = Path(forbidden_inside).resolve()
            if inner == outer or outer in inner.parents:
                raise OutputError(
                    "the output directory is inside the capture",
                    self.path,
                    fix="choose an --out outside the capture directory",
                )
            if inner in outer.parents:
                raise OutputError(
                    "the output directory contains the capture",
                    self.path,
                    fix="choose an --out that does not hold the capture",
                )

    @property
    def staging(self) -> Path:
        return self.path / STAGING

    @contextlib.contextmanager
    def _os_errors(self, doing: str, fix: str = "choose another --out"):
        """Turn an OSError (no space, too long a name, no permission, ...) into an exit-2
        OutputError naming the path it is about."""
        try:
            yield
        except OSError as exc:
            where = (
                exc.filename if isinstance(exc.filename, (str, bytes, os.PathLike)) else self.path
            )
            where = os.fsdecode(where)
            raise OutputError(f"{doing} ({exc.strerror or exc})", where, fix=fix) from None

    def claim(self) -> None:
        with self._os_errors("cannot use the output directory"):
            self._claim()

    def _claim(self) -> None:
        out = self.path
        if out.exists() and not out.is_dir():
            raise OutputError(
                "output path exists and is not a directory", out, fix="choose another --out"
            )
        if out.is_dir():
            self._survey()  # refuse someone's folder before writing a lock file in it
        with self._os_errors("cannot create the output directory", "choose a writable --out"):
            out.mkdir(parents=True, exist_ok=True)
        self._take_lock()
        try:
            leftover = self._survey().staging
            if leftover is not None:  # left by a killed run: only difftex's names, checked
                _remove_checked(self.staging, *leftover)
            self.staging.mkdir()
            self._made_staging = True
        except BaseException:
            self.release()
            raise

    def _take_lock(self) -> None:
        if fcntl is not None:
            return self._take_flock()
        lock = self.path / LOCK
        me = f"{os.getpid()} {socket.gethostname()}\n".encode()
        for _ in range(3):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    pid_text, _, host = lock.read_text().partition(" ")
                    pid = int(pid_text)
                except (OSError, ValueError):
                    pid, host = -1, ""
                if pid > 0 and host.strip() == socket.gethostname() and not _alive(pid):
                    try:
                        os.unlink(lock)  # stale: its run was killed
                    except FileNotFoundError:
                        pass
                    continue
                if pid < 0:  # being written right now by another run, or unreadable
                    raise OutputError(
                        "another difftex run is starting in this output directory",
                        self.path,
                        fix=f"wait for it, or remove {LOCK} if no run is active",
                    ) from None
                raise OutputError(
                    f"another difftex run (pid {pid}) is writing to this output directory",
                    self.path,
                    fix="wait for it to finish or choose another --out",
                ) from None
            except OSError as exc:
                raise OutputError(
                    f"cannot write to the output directory ({exc.strerror})",
                    self.path,
                    fix="choose a writable --out",
                ) from None
            with os.fdopen(fd, "wb") as fh:
                fh.write(me)
            self._claimed = True
            return
        raise OutputError(
            "could not lock the output directory",
            self.path,
            fix=f"remove {LOCK} if no run is active",
        )

    def _take_flock(self) -> None:
        """Hold an exclusive ``flock`` on OUT/.difftex-lock for the run. The kernel drops it
        when the process dies, however it dies, so a killed run's lock file is simply locked
        again; reading pids and unlinking stale files (the fallback) can let two runs that
        take over the same stale lock both proceed."""
        lock = self.path / LOCK
        for _ in range(10):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_RDWR | getattr(os, "O_NOFOLLOW", 0), 0o644)
            except OSError as exc:
                raise OutputError(
                    f"cannot write to the output directory ({exc.strerror})",
                    self.path,
                    fix="choose a writable --out",
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                text = os.read(fd, 200).decode(errors="replace")
                os.close(fd)
                pid = text.split(" ")[0].strip()
                who = f" (pid {pid})" if pid.isdigit() else ""
                raise OutputError(
                    f"another difftex run{who} is writing to this output directory",
                    self.path,
                    fix="wait for it to finish or choose another --out",
                ) from None
            try:
                same = os.stat(lock).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # its holder removed it as we opened it: lock the new file
                os.close(fd)
                continue
            pid_text, _, host = os.read(fd, 200).decode(errors="replace").partition(" ")
            if (
                pid_text.strip().isdigit()
                and int(pid_text) != os.getpid()
                and host.strip() == socket.gethostname()
                and _alive(int(pid_text))
            ):
                os.close(fd)  # a live run that locks by pid file only (older difftex)
                raise OutputError(
                    f"another difftex run (pid {int(pid_text)}) is writing to "
                    f"this output directory",
                    self.path,
                    fix="wait for it to finish or choose another --out",
                )
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
            self._lock_fd = fd
            self._claimed = True
            return
        raise OutputError("could not lock the output directory", self.path, fix="try again")

    def _survey(self, check_staging: bool = True) -> _Survey:
        """What OUT holds, refused (OutputError) unless every file in it is one a difftex run's
        record lists, unchanged, and --overwrite allows replacing it. Reads only."""
        out = self.path
        found: list[str] = []
        dirs: list[str] = []
        foreign: list[str] = []
        staging = None
        for entry in sorted(os.scandir(out), key=lambda e: e.name):
            name, path = entry.name, out / entry.name
            if name in (LOCK, JOURNAL, STAGING):
                want_dir = name == STAGING
                kind_ok = (
                    entry.is_dir(follow_symlinks=False)
                    if want_dir
                    else entry.is_file(follow_symlinks=False)
                )
                if entry.is_symlink() or not kind_ok:
                    raise OutputError(
                        f"{name} in the output directory is not difftex's (a link "
                        f"or an unexpected kind of file)",
                        out,
                        fix=f"remove {name}, or choose another --out",
                    )
                if want_dir and check_staging:
                    staging = _walk(path, "")
                    odd = [rel for rel in staging[0] if not _staged_name(rel)] + [
                        rel + "/" for rel in staging[1] if rel.split("/")[0] not in RUN_DIRS
                    ]
                    if odd:
                        raise OutputError(
                            f"{STAGING} in the output directory holds files "
                            f"difftex did not put there ({_some(odd)})",
                            path,
                            fix=f"move them out and remove {STAGING}, or choose another --out",
                        )
            elif name.startswith(".") and name.endswith(".tmp"):
                continue  # never difftex's in OUT itself, and never touched
            elif name in RUN_DIRS:
                if entry.is_symlink() or not entry.is_dir(follow_symlinks=False):
                    raise OutputError(
                        f"{name} in the output directory is not a folder (a file "
                        f"or a link), so not difftex's",
                        path,
                        fix="move it out of OUT, or choose another --out",
                    )
                files, subdirs = _walk(path, name)
                found += files
                dirs += subdirs + [name]
            elif name in RUN_FILES:
                if entry.is_symlink() or not entry.is_file(follow_symlinks=False):
                    raise OutputError(
                        f"{name} in the output directory is not a file (a folder "
                        f"or a link), so not difftex's",
                        path,
                        fix="move it out of OUT, or choose another --out",
                    )
                found.append(name)
            else:
                foreign.append(name)
        if foreign:
            raise OutputError(
                f"the output directory holds files difftex did not write ({_some(foreign)})",
                out,
                fix="choose an empty or new --out",
            )
        record, complete = None, False
        if "report.json" in found:
            found.remove("report.json")
            data = _read_json(out / "report.json")
            if isinstance(data, dict) and data.get("difftex_report") == 1:
                record = _parse_record(data.get(MANIFEST_KEY))
            if record is None:
                raise OutputError(
                    "report.json in the output directory has no valid record of "
                    f"the files its run wrote ('{MANIFEST_KEY}'), so nothing in "
                    "OUT is known to be difftex's (hand-written, or an older "
                    "difftex's)",
                    out / "report.json",
                    fix="move OUT's files elsewhere yourself, or choose another --out",
                )
            complete = True
        elif (out / JOURNAL).exists():
            data = _read_json(out / JOURNAL)
            if isinstance(data, dict) and data.get("difftex_commit") == 1:
                record = _parse_record(data.get("files"))
            if record is None:
                raise OutputError(
                    f"{JOURNAL} in the output directory is not difftex's",
                    out / JOURNAL,
                    fix=f"remove {JOURNAL}, or choose another --out",
                )
        if record is None and found:
            raise OutputError(
                f"the output directory holds {_some(found)} but no record of a "
                f"difftex run that wrote them (report.json or {JOURNAL})",
                out,
                fix="move them out of OUT, or choose an empty or new --out",
            )
        if record is not None and not self.overwrite:
            if complete:
                raise OutputError(
                    "the output directory holds a previous run",
                    out,
                    fix="pass --overwrite to replace it, or choose another --out",
                )
            raise OutputError(
                "the output directory holds an incomplete run (no valid report.json)",
                out,
                fix="pass --overwrite to replace it, or choose another --out",
            )
        for rel in found:
            if rel not in record:
                raise OutputError(
                    f"{rel} in the output directory was not written by difftex "
                    f"(its run's record does not list it)",
                    out / rel,
                    fix="move it out of OUT (difftex removes only what it wrote), "
                    "or choose another --out",
                )
            if _file_digest(out / rel) not in record[rel]:
                raise OutputError(
                    f"{rel} in the output directory was changed since difftex wrote it",
                    out / rel,
                    fix="move it out of OUT to keep it, or choose another --out",
                )
        return _Survey(found, dirs, complete, record or {}, staging)

    def write_image(self, name: str, image) -> Path:
        return self.write_bytes(name, encode_image(image, Path(name).suffix or ".png"))

    def write_bytes(self, name: str, data: bytes) -> Path:
        if not _run_path(name):  # a stage's debug name with '..' or a slash at the wrong place
            raise ValueError(f"{name!r} is not a path difftex writes in a run directory")
        path = self.staging / name
        with self._os_errors(
            f"cannot write {name}",
            "free some space or choose another --out (a previous run in it is kept as it was)",
        ):
            write_atomic(path, data)
        if name != "report.json":
            self._written[name] = (len(data), hashlib.sha256(data).hexdigest())
        return path

    def staged_files(self) -> list[str]:
        """The run files staged so far (relative paths, sorted), report.json aside."""
        return sorted(self._written)

    def write_report(self, report: dict) -> Path:
        """Stage report.json with the record (``outputs``) of every file staged before it."""
        report[MANIFEST_KEY] = {
            rel: {"size": size, "sha256": digest}
            for rel, (size, digest) in sorted(self._written.items())
        }
        return self.write_bytes("report.json", json.dumps(report, indent=2).encode() + b"\n")

    def commit(self, before_report=None) -> None:
        """Replace the previous run's recorded files with the staged run; report.json last.

        ``before_report``: called with the pictures in OUT, report.json not yet (a hook)."""
        with self._os_errors(
            "cannot move the new run into the output directory",
            "free some space or fix the permissions, then run again with --overwrite",
        ):
            self._commit(before_report)

    def _commit(self, before_report=None) -> None:
        out = self.path
        old = self._survey(check_staging=False)  # refused here if OUT changed during the run
        new = dict(self._written)
        journal = {}
        for rel in sorted(set(old.files) | set(new)):
            entries = sorted(old.record.get(rel, ())) if rel in old.files else []
            if rel in new:
                entries.append(new[rel])
            journal[rel] = [{"size": size, "sha256": digest} for size, digest in entries]
        write_atomic(
            out / JOURNAL,
            json.dumps({"difftex_commit": 1, "files": journal}, indent=1).encode() + b"\n",
        )
        _fsync_dir(out)
        if old.complete:
            os.unlink(out / "report.json")
        emptied = set()
        for rel in old.files:
            if rel not in new:
                os.unlink(out / rel)
                emptied.update(str(p) for p in Path(rel).parents if str(p) != ".")
        for rel in sorted(new):
            target = out / rel
            target.parent.mkdir(parents=True, exist_ok=True)  # debug/: a real folder, checked
            os.replace(self.staging / rel, target)
        for rel in sorted(emptied, key=lambda r: -r.count("/")):
            try:
                os.rmdir(out / rel)  # only folders whose files difftex just removed
            except OSError:
                pass
        if before_report is not None:
            before_report()
        if (self.staging / "report.json").exists():
            os.replace(self.staging / "report.json", out / "report.json")
            _fsync_dir(out)
            os.unlink(out / JOURNAL)
        _fsync_dir(out)

    def release(self) -> None:
        if self._made_staging:
            shutil.rmtree(self.staging, ignore_errors=True)  # the folder this run made
            self._made_staging = False
        if self._claimed:
            try:
                os.unlink(self.path / LOCK)
            except OSError as exc:
                if exc.errno != errno.ENOENT:
                    log.warning("could not remove %s (%s)", self.path / LOCK, exc.strerror)
            finally:
                if self._lock_fd is not None:
                    os.close(self._lock_fd)  # after the unlink: see _take_flock
                    self._lock_fd = None
            self._claimed = False


class _Survey:
    """OUT as :meth:`OutputDir._survey` found it: the previous run's files (relative paths,
    each checked against ``record``: path -> {(size, sha256)}) and folders, whether it is
    complete (a valid report.json), and a leftover staging folder's (files, folders)."""

    def __init__(self, files, dirs, complete, record, staging):
        self.files, self.dirs, self.complete = files, dirs, complete
        self.record, self.staging = record, staging


_HEX64 = re.compile(r"[0-9a-f]{64}")


def _some(names: list[str]) -> str:
    return ", ".join(names[:3]) + ("..." if len(names) > 3 else "")


def _run_path(rel: str) -> bool:
    """Whether ``rel`` ('/'-separated, relative to OUT) is a path difftex writes in a run."""
    if rel in RUN_FILES:
        return True
    parts = rel.split("/")
    return (
        len(parts) >= 2
        and parts[0] in RUN_DIRS
        and "\\" not in rel
        and "\0" not in rel
        and all(part not in ("", ".", "..") for part in parts)
    )


def _staged_name(rel: str) -> bool:
    """A name difftex writes in its staging folder: an output, a debug picture, or the
    temporary file of one being written."""
    folder, _, name = rel.rpartition("/")
    if name.startswith(".") and name.endswith(".tmp"):
        return folder == "" or _run_path(folder + "/x")
    return _run_path(rel) and (rel in RUN_FILES or rel.endswith(".png"))


def _walk(path: Path, rel: str) -> tuple[list[str], list[str]]:
    """Regular files and folders under ``path`` (relative, '/'-separated, folders deepest
    first); a link or anything else is refused, since difftex writes neither."""
    files: list[str] = []
    dirs: list[str] = []
    for entry in sorted(os.scandir(path), key=lambda e: e.name):
        sub = f"{rel}/{entry.name}" if rel else entry.name
        if entry.is_symlink() or not (
            entry.is_file(follow_symlinks=False) or entry.is_dir(follow_symlinks=False)
        ):
            raise OutputError(
                "a link or special file where difftex writes only files and folders",
                Path(path) / entry.name,
                fix="move it out of the output directory, or choose another --out",
            )
        if entry.is_dir(follow_symlinks=False):
            more_files, more_dirs = _walk(Path(path) / entry.name, sub)
            files += more_files
            dirs += more_dirs + [sub]
        else:
            files.append(sub)
    return files, dirs


def _remove_checked(root: Path, files: list[str], dirs: list[str]) -> None:
    """Remove the checked files and folders under ``root``, then ``root``: never a tree walk,
    so whatever appeared since the check stays (and the rmdir says so)."""
    for rel in files:
        os.unlink(root / rel)
    for rel in dirs:
        os.rmdir(root / rel)
    os.rmdir(root)


def _file_digest(path: Path) -> tuple[int, str]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
            size += len(chunk)
    return size, h.hexdigest()


def _read_json(path: Path, limit: int = 64 << 20):
    """The JSON document at ``path``, or None when unreadable, not JSON, or over ``limit``."""
    try:
        if os.stat(path).st_size > limit:
            return None
        return json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None


def _parse_record(files) -> dict[str, set[tuple[int, str]]] | None:
    """A report's manifest ({path: entry}) or the journal's ({path: [entry, ...]}) as
    {path: {(size, sha256)}}; None when malformed (then it proves nothing)."""
    if not isinstance(files, dict):
        return None
    record = {}
    for rel, value in files.items():
        if not isinstance(rel, str) or rel == "report.json" or not _run_path(rel):
            return None
        entries = set()
        for item in value if isinstance(value, list) else [value]:
            size = item.get("size") if isinstance(item, dict) else None
            digest = item.get("sha256") if isinstance(item, dict) else None
            if (
                type(size) is not int
                or size < 0
                or not isinstance(digest, str)
                or not _HEX64.fullmatch(digest)
            ):
                return None
            entries.add((size, digest))
        if not entries:
            return None
        record[rel] = entries
    return record


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
