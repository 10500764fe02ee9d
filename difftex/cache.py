"""Content-addressed cache of stage outputs.

A stage's outputs are stored under a key derived from everything that determines them: the
plugin's name and version, the digest of its module's source, difftex's version, its
parameters, the pipeline seed and stage id (they seed its RNG), and the keys of its inputs. So
re-running a pipeline with only the segmenter swapped reuses selection, alignment and
compositing, and changing one parameter recomputes that stage and those after it.

Entries are JSON plus ``.npz`` files loaded with ``allow_pickle=False``. The JSON holds the
SHA-256 and size of each ``.npz`` and a SHA-256 over all of itself (metadata, record and those
payload digests), and every entry is verified before use: a corrupt, partial, stale or edited
entry is a miss with a warning and is recomputed, never trusted. Files are read with
:func:`difftex.safeio.read_regular` (regular files only, size-capped), so a FIFO or a device in
an entry cannot hang a run or exhaust memory. Entries are built in a temporary folder and renamed
into place, so concurrent runs sharing a cache are safe.
"""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import logging
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .artifacts import ARTIFACT_TYPES, Artifact, jsonable
from .safeio import read_regular

log = logging.getLogger("difftex")
FORMAT = 2
#: the largest ``entry.json`` and ``.npz`` a load reads; larger stage outputs are not cached
MAX_ENTRY_BYTES = 16 * 2**20
MAX_ARRAYS_BYTES = 2**30


def default_cache_dir() -> Path:
    """``$DIFFTEX_CACHE_DIR``, else ``$XDG_CACHE_HOME/difftex``, else ``~/.cache/difftex``."""
    env = os.environ.get("DIFFTEX_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "difftex"


_SOURCE_DIGESTS: dict[str, str] = {}


def code_digest(cls: type) -> str:
    """SHA-256 of the code a stage's results depend on.

    Coarse on purpose, because a stale cache is worse than a recomputation: every ``.py`` file
    beside the module of each class in the stage's MRO (for a built-in stage, its whole family
    package, e.g. ``plugins/fit/``) and the ``kernels/*.cl`` beside them, plus what those files
    import, followed transitively: another family package whole, and a shared module
    (``difftex.geometry``, ``difftex.imaging``, a module directly in ``plugins/``) by its file.
    The framework's other modules are covered by difftex's version in the key.

    Notes
    -----
    Files enter the digest under their path inside their package, so an editable and an
    installed copy of the same code digest alike.
    """
    import ast
    import importlib.util

    key = f"{cls.__module__}.{cls.__qualname__}"
    if key in _SOURCE_DIGESTS:
        return _SOURCE_DIGESTS[key]
    # the folders whose modules are shared one by one, not as a family, and their package names
    shared_roots = {}
    for pkg in ("difftex", "difftex.plugins"):
        for folder in importlib.util.find_spec(pkg).submodule_search_locations or ():
            shared_roots[Path(folder).resolve()] = pkg
    files: dict[Path, None] = {}
    pending = []
    for klass in cls.__mro__:
        if klass.__module__ in ("builtins", "difftex.stage"):
            continue
        try:
            pending.append((klass.__module__, Path(inspect.getfile(klass)).resolve()))
        except (OSError, TypeError):
            continue
    own_top = cls.__module__.partition(".")[0]
    while pending:
        module, path = pending.pop()
        if path in files:
            continue
        group = (
            [path]
            if path.parent in shared_roots
            else (sorted(path.parent.glob("*.py")) + sorted((path.parent / "kernels").glob("*.cl")))
        )
        for src in group:
            files[src] = None
            if src.suffix != ".py":
                continue
            package = module.rpartition(".")[0] if src.name != "__init__.py" else module
            try:
                tree = ast.parse(src.read_bytes())
            except (OSError, SyntaxError, ValueError):
                continue
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    base = node.module or ""
                    if node.level:
                        base = ".".join(
                            package.split(".")[: len(package.split(".")) - node.level + 1]
                            + ([base] if base else [])
                        )
                    names = [base] + [f"{base}.{a.name}" for a in node.names]
                else:
                    continue
                for name in names:
                    followed = name.startswith(
                        ("difftex.plugins.", "difftex.geometry", "difftex.imaging")
                    ) or (own_top != "difftex" and name.partition(".")[0] == own_top)
                    if not followed:
                        continue
                    try:
                        spec = importlib.util.find_spec(name)
                    except (ImportError, ValueError):
                        continue
                    if spec is not None and spec.origin and spec.origin.endswith(".py"):
                        pending.append((name, Path(spec.origin).resolve()))

    def label(src: Path) -> str:
        # "difftex.plugins:fit/kernels/anneal.cl": the same for an editable and an installed copy
        for root in sorted(shared_roots, key=lambda p: -len(p.parts)):
            if src.is_relative_to(root):
                return f"{shared_roots[root]}:{src.relative_to(root).as_posix()}"
        return f"{src.parent.name}/{src.name}"

    h = hashlib.sha256(key.encode())
    for name, src in sorted((label(p), p) for p in files):
        try:
            h.update(name.encode() + hashlib.sha256(src.read_bytes()).digest())
        except OSError:
            pass
    _SOURCE_DIGESTS[key] = h.hexdigest()
    return _SOURCE_DIGESTS[key]


def stage_key(
    *,
    plugin: str,
    version: str,
    code: str,
    params: dict,
    seed: int,
    stage_id: str,
    inputs: dict[str, str],
    context: dict | None = None,
) -> str:
    """The cache key of one stage execution; ``context``: what else the results depend on
    (:meth:`difftex.stage.Stage.cache_context`, e.g. the OpenCL device)."""
    fields = {
        "format": FORMAT,
        "difftex": __version__,
        "plugin": plugin,
        "version": version,
        "code": code,
        "params": jsonable(params),
        "seed": seed,
        "stage_id": stage_id,
        "inputs": inputs,
    }
    if context:
        fields["context"] = jsonable(context)
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


class StageCache:
    """Stores and retrieves ``{slot: artifact}`` dicts plus the stage's report record.

    Reading and writing the cache never fails a run: an entry that cannot be read or verified is
    a miss (with a warning) and the stage recomputes; a cache that cannot be written (missing
    permission, a file where the folder should be, a full disk) is warned about once and the
    run goes on without storing."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else default_cache_dir()
        self._unwritable = False  # warned once; later stores are skipped
        self._unreadable = False  # warned once

    def _dir(self, key: str) -> Path:
        return self.root / "stages" / key[:2] / key

    def load(self, key: str, outputs: dict[str, type]) -> tuple[dict[str, Any], dict] | None:
        """The cached outputs and record, or None when absent, damaged, stale or tampered."""
        entry = self._dir(key)
        meta_path = entry / "entry.json"
        try:
            os.lstat(meta_path)
        except (FileNotFoundError, NotADirectoryError):  # absent (or the root is a file)
            return None
        except OSError as exc:  # e.g. no permission on the folder: warned about once
            if not self._unreadable:
                log.warning(
                    "cannot read the stage cache at %s (%s); running without it; set "
                    "DIFFTEX_CACHE_DIR to a readable folder or pass --no-cache",
                    self.root,
                    exc.strerror or exc,
                )
            self._unreadable = True
            return None
        try:
            meta = _verified_entry(read_regular(meta_path, MAX_ENTRY_BYTES, "cache entry"), key)
            artifacts = {}
            for slot in outputs:
                info = meta["outputs"][slot]
                cls = ARTIFACT_TYPES[info["kind"]]
                arrays = {}
                if info["arrays"]:
                    arrays = _load_arrays(entry, info)
                artifacts[slot] = cls.from_state(info["meta"], arrays)
            return artifacts, meta.get("record", {})
        except Exception as exc:  # damaged or tampered entries are recomputed, never trusted
            log.warning(
                "cache entry %s is damaged (%s); recomputing", key[:12], " ".join(str(exc).split())
            )
            _discard(entry)
            return None

    def _cannot_write(self, exc: BaseException) -> None:
        if not self._unwritable:
            reason = getattr(exc, "strerror", None) or exc
            log.warning(
                "cannot write the stage cache at %s (%s); running without caching; "
                "set DIFFTEX_CACHE_DIR to a writable folder or pass --no-cache",
                self.root,
                reason,
            )
        self._unwritable = True

    def store(self, key: str, artifacts: dict[str, Artifact], record: dict) -> None:
        """Write an entry atomically; failures only cost the cache, never the run."""
        if self._unwritable:
            return
        final = self._dir(key)
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key[:12]}.", dir=final.parent))
        except OSError as exc:
            self._cannot_write(exc)
            return
        try:
            outputs = {}
            for slot, artifact in artifacts.items():
                meta, arrays = artifact.to_state()
                info = {
                    "kind": artifact.kind,
                    "meta": jsonable(meta),
                    "arrays": None,
                    "sha256": None,
                    "size": None,
                }
                if arrays:
                    buf = io.BytesIO()
                    np.savez(buf, **arrays)
                    raw = buf.getvalue()
                    if len(raw) > MAX_ARRAYS_BYTES:  # load() would refuse it: do not store
                        log.info("stage output %s is too large to cache (%d bytes)", slot, len(raw))
                        shutil.rmtree(tmp, ignore_errors=True)
                        return
                    name = f"{len(outputs)}.npz"  # not the slot name: slots may be any string
                    _write_file(tmp / name, raw)
                    info.update(arrays=name, sha256=hashlib.sha256(raw).hexdigest(), size=len(raw))
                outputs[slot] = info
            body = {"format": FORMAT, "key": key, "outputs": outputs, "record": jsonable(record)}
            body["digest"] = _body_digest(body)
            _write_file(tmp / "entry.json", _canonical(body))
            try:
                os.rename(tmp, final)
            except OSError:  # another run stored the same key first: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except OSError as exc:  # ENOSPC, EDQUOT, EROFS, EIO ...
            shutil.rmtree(tmp, ignore_errors=True)
            self._cannot_write(exc)
        except Exception as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            log.warning("could not cache stage outputs (%s)", exc)


def _write_file(path: Path, raw: bytes) -> None:
    """Create ``path`` (it must not exist) holding ``raw``."""
    with open(path, "xb") as f:
        f.write(raw)


def _canonical(body: dict) -> bytes:
    """The one serialisation of an entry, so that its digest can be recomputed after parsing."""
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def _body_digest(body: dict) -> str:
    """SHA-256 of everything in an entry but its ``digest`` field: the metadata, the record and
    (through their ``sha256`` and ``size``) the payloads."""
    return hashlib.sha256(_canonical({k: v for k, v in body.items() if k != "digest"})).hexdigest()


def _verified_entry(raw: bytes, key: str) -> dict:
    """The parsed ``entry.json`` once its format, key and digest match; raises ValueError."""
    meta = json.loads(raw)
    if not isinstance(meta, dict):
        raise ValueError("entry.json is not an object")
    if meta.get("format") != FORMAT or meta.get("key") != key:
        raise ValueError("format or key mismatch")
    if meta.get("digest") != _body_digest(meta):
        raise ValueError("entry.json does not match its digest")
    return meta


def _load_arrays(entry: Path, info: dict) -> dict[str, np.ndarray]:
    """The arrays of one output, after checking the payload's size and SHA-256 and the sizes
    its members expand to (so that no entry can make a load use unbounded memory)."""
    name, size = info["arrays"], info["size"]
    if not isinstance(name, str) or "/" in name or name.startswith(".") or os.sep in name:
        raise ValueError(f"bad payload name {name!r}")
    if not isinstance(size, int) or not 0 < size <= MAX_ARRAYS_BYTES:
        raise ValueError(f"bad payload size {size!r}")
    raw = read_regular(entry / name, size, "cache payload", follow_symlinks=False)
    if len(raw) != size or hashlib.sha256(raw).hexdigest() != info["sha256"]:
        raise ValueError(f"checksum mismatch for {name}")
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:  # np.savez writes stored members
        if sum(member.file_size for member in archive.infolist()) > size:
            raise ValueError(f"{name} expands beyond its size")
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        return {array: npz[array] for array in npz.files}


def _discard(entry: Path) -> None:
    """Remove a damaged entry so that the recomputed one can take its place; a symlink or file
    in its place is unlinked (never followed), a folder renamed away first and then deleted."""
    try:
        if entry.is_symlink() or not entry.is_dir():
            entry.unlink()
            return
        doomed = Path(tempfile.mkdtemp(prefix=".discard.", dir=entry.parent))
        os.rename(entry, doomed / "entry")
        shutil.rmtree(doomed, ignore_errors=True)
    except OSError:
        shutil.rmtree(entry, ignore_errors=True)
