"""``difftex run --capture FOLDER`` on a plain folder of photos: an import into the cache.

The imported capture goes to ``<cache>/imports/<digest>`` (the cache dir of
:func:`difftex.cache.default_cache_dir`: ``$DIFFTEX_CACHE_DIR``, else ``~/.cache/difftex``), the
digest covering the photos' names and *contents* (a SHA-256 of each file's bytes, never its size
or mtime, which a rewrite can keep) and the importer's format, so an unchanged folder is imported
once and a changed one again. Beside each import, ``<digest>.json`` records the SHA-256 of every
file in it, and a cached import is verified against it before it is reused: an edited or damaged
import is a miss with a warning and is imported again. The user's folder is only read. Frames are
hard links where the file system allows (no second copy of the photos), else copies.

``--capture VIDEO`` is imported the same way, keyed by the video's content (with the
importer's defaults: 60 sampled windows, no log). :func:`capture_source` decides what a
``--capture`` path is, and names the suffixes it found and the ones it takes when a folder is
neither a capture nor a photo folder.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

from ..cache import default_cache_dir
from ..capture import CAPTURE_FILE
from ..errors import CaptureError, OutputError
from ..safeio import UnsafeFileError, open_regular, read_regular
from .formats import IMPORT_FORMAT, PHOTO_SUFFIXES, VIDEO_SUFFIXES

# .photos and .video (numpy, OpenCV and the rest of the importer) load when a folder or a
# video is imported: `run --capture CAPTURE_DIR` does without them

log = logging.getLogger("difftex.importer")
IMPORTS_DIR = "imports"
#: the largest photo (or imported frame) whose bytes are hashed; far above any phone photo
MAX_PHOTO_BYTES = 2**30
_MANIFEST_BYTES = 16 * 2**20
_CHUNK = 1 << 20


def folder_has_images(path) -> bool:
    """True for a folder (not a capture: no capture.yaml) that holds at least one photo."""
    folder = Path(path)
    if not folder.is_dir() or (folder / CAPTURE_FILE).exists():
        return False
    try:
        return any(
            p.is_file() and not p.name.startswith(".") and p.suffix.lower() in PHOTO_SUFFIXES
            for p in folder.iterdir()
        )
    except OSError:
        return False


def file_digest(path: Path, what: str = "photo") -> tuple[str, tuple[int, int]]:
    """SHA-256 of a regular file's bytes (read in chunks) and its (device, inode); raises
    :class:`~difftex.safeio.UnsafeFileError` for a FIFO, a device or a file over the cap."""
    h = hashlib.sha256()
    with open_regular(path, MAX_PHOTO_BYTES, what) as f:
        st = os.fstat(f.fileno())
        left = MAX_PHOTO_BYTES
        while chunk := f.read(min(_CHUNK, left + 1)):
            left -= len(chunk)
            if left < 0:
                raise UnsafeFileError("grew past the size limit while being read", path, what)
            h.update(chunk)
    return h.hexdigest(), (st.st_dev, st.st_ino)


def _photo_digests(folder: Path) -> list[tuple[str, str, tuple[int, int]]]:
    """(name, content digest, (device, inode)) of each photo, in import order."""
    from .photos import list_photo_files

    return [(p.name, *file_digest(p)) for p in list_photo_files(folder)]


def _listing_digest(photos) -> str:
    h = hashlib.sha256(f"difftex-import-{IMPORT_FORMAT}-content\n".encode())
    for name, digest, _ in photos:
        h.update(f"{name}\0{digest}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()


def folder_digest(folder: Path) -> str:
    """SHA-256 over the import format and each photo's name and content digest."""
    return _listing_digest(_photo_digests(Path(folder)))


def _import_files(target: Path, known: dict[tuple[int, int], str]) -> dict[str, str]:
    """``{relative path: SHA-256}`` of every file of an import; a frame that is a hard link to
    a photo just hashed (same device and inode) reuses that photo's digest instead of being
    read again."""
    files = {}
    for path in sorted(target.rglob("*")):
        if path.is_dir() and not path.is_symlink():
            continue
        rel = path.relative_to(target).as_posix()
        st = path.lstat()
        digest = known.get((st.st_dev, st.st_ino))
        files[rel] = digest if digest is not None else file_digest(path, "imported frame")[0]
    return files


def _manifest_digest(body: dict) -> str:
    blob = json.dumps(
        {k: v for k, v in body.items() if k != "digest"}, sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _write_manifest(target: Path, key: str, files: dict[str, str]) -> None:
    """Record the import's files beside it, atomically; failing only costs the verification."""
    body = {"format": 1, "key": key, "files": files}
    body["digest"] = _manifest_digest(body)
    try:
        fd, tmp = tempfile.mkstemp(prefix=".manifest.", dir=target.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(body, f, sort_keys=True)
        os.replace(tmp, target.with_suffix(".json"))
    except OSError as exc:
        log.warning(
            "cannot record the import at %s (%s); it will be imported again next time",
            target,
            exc.strerror or exc,
        )
        try:
            os.unlink(tmp)
        except (OSError, UnboundLocalError):
            pass


def _verify(target: Path, key: str, known: dict[tuple[int, int], str]) -> str | None:
    """None when the import at ``target`` is exactly what was recorded, else the reason."""
    try:
        body = json.loads(
            read_regular(target.with_suffix(".json"), _MANIFEST_BYTES, "import record")
        )
        if (
            not isinstance(body, dict)
            or body.get("key") != key
            or body.get("digest") != _manifest_digest(body)
        ):
            return "its record does not match"
        if _import_files(target, known) != body.get("files"):
            return "its files changed"
    except (OSError, ValueError, UnsafeFileError) as exc:
        return f"it cannot be verified ({' '.join(str(exc).split())})"
    return None


def _discard(target: Path) -> None:
    """Move a stale import out of the way (then delete it) so that it can be imported again."""
    try:
        doomed = Path(tempfile.mkdtemp(prefix=".discard.", dir=target.parent))
        os.rename(target, doomed / "import")
        shutil.rmtree(doomed, ignore_errors=True)
    except OSError:
        shutil.rmtree(target, ignore_errors=True)


def import_folder(path, out=None) -> Path:
    """Import photo folder ``path`` (defaults: no log, automatic reference) and return the
    capture directory: ``out`` if given, else the cache entry (reused when unchanged and
    verified)."""
    from .photos import import_photos

    folder = Path(path)
    if out is not None:
        import_photos(folder, out)
        return Path(out)
    photos = _photo_digests(folder)
    key = _listing_digest(photos)
    known = {inode: digest for _, digest, inode in photos}
    return _cached_import(
        folder, key, known, lambda target: import_photos(folder, target, link=True)
    )


def video_digest(video: Path) -> str:
    """SHA-256 over the import format and the video's content digest (not its name)."""
    digest, _ = file_digest(Path(video), "video")
    return hashlib.sha256(f"difftex-import-{IMPORT_FORMAT}-video\n{digest}\n".encode()).hexdigest()


def import_video_cached(path) -> Path:
    """Import video ``path`` with the importer's defaults into the cache (reused when the
    video's content is unchanged and the import verifies) and return the capture directory."""
    from .video import import_video

    video = Path(path)
    return _cached_import(
        video, video_digest(video), {}, lambda target: import_video(video, target)
    )


def capture_source(path) -> Path:
    """The capture directory for ``run --capture PATH``: a video file or a plain photo folder
    is imported into the cache first; a capture directory (or a missing path) is returned as
    it is, for :func:`difftex.capture.open_capture` to check. A folder that is neither a capture
    nor holds any photo is refused here, naming what it holds and what is taken."""
    path = Path(path)
    if path.suffix.lower() in VIDEO_SUFFIXES and not path.is_dir():
        if not path.exists():
            raise CaptureError("video file not found", path, fix="check the path")
        return import_video_cached(path)
    if path.is_file():
        raise CaptureError(
            f"--capture takes a capture directory, a photo folder or a video "
            f"({', '.join(VIDEO_SUFFIXES)}), not a {path.suffix or 'suffix-less'} "
            f"file",
            path,
            fix="pass the folder that holds capture.yaml or the photos, or a video file",
        )
    if folder_has_images(path):
        return import_folder(path)
    if path.is_dir() and not (path / CAPTURE_FILE).exists():
        from .photos import suffixes_found

        found = suffixes_found(path)
        held = f"it holds {', '.join(found)} files" if found else "it holds no files"
        raise CaptureError(
            f"neither a capture (no {CAPTURE_FILE}) nor a photo folder: {held}",
            path,
            fix=f"pass a folder of {', '.join(PHOTO_SUFFIXES)} photos, a "
            f"video, or a capture directory",
        )
    return path


def _cached_import(source: Path, key: str, known: dict, run_import) -> Path:
    """The verified cache entry ``imports/<key>``, made by ``run_import(target)`` if absent or
    stale; ``known`` maps (device, inode) of already hashed source files to their digests."""
    imports = default_cache_dir() / IMPORTS_DIR
    target = imports / key[:24]
    try:
        imports.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"cannot create the import cache: {exc.strerror or exc}",
            imports,
            fix="set DIFFTEX_CACHE_DIR to a writable folder, or run "
            "'difftex import SOURCE --out OUT' and pass --capture OUT",
        ) from None
    if target.exists() or target.is_symlink():
        reason = _verify(target, key, known)
        if reason is None:
            log.info("using the import of %s cached at %s", source, target)
            return target
        log.warning(
            "the cached import %s is stale or damaged (%s); importing again", target, reason
        )
        _discard(target)
    try:
        result = run_import(target)
    except OutputError:
        if (target / CAPTURE_FILE).is_file():  # another run imported it meanwhile
            _write_manifest(target, key, _import_files(target, known))
            return target
        raise
    _write_manifest(target, key, _import_files(target, known))
    log.info("difftex: %s", result.summary())
    return target
