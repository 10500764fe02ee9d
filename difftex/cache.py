"""Content-addressed cache of stage outputs.

A stage's outputs are stored under a key derived from everything that determines them: the
plugin's name and version, the digest of its module's source, difftex's version, its
parameters, the pipeline seed and stage id (they seed its RNG), and the keys of its inputs. So
re-running a pipeline with only the segmenter swapped reuses selection, alignment and
compositing, and changing one parameter recomputes that stage and those after it.

Entries are JSON plus an ``.npz`` loaded with ``allow_pickle=False``; the JSON holds the SHA-256
of the ``.npz`` and a corrupt or partial entry is recomputed, never trusted. Entries are built in
a temporary folder and renamed into place, so concurrent runs sharing a cache are safe.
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
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .artifacts import ARTIFACT_TYPES, Artifact, jsonable

log = logging.getLogger("difftex")
FORMAT = 1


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
    beside the module of each class in the stage's MRO (its helpers live there), and the
    ``kernels/*.cl`` folder beside them."""
    key = f"{cls.__module__}.{cls.__qualname__}"
    if key not in _SOURCE_DIGESTS:
        folders = []
        for klass in cls.__mro__:
            if klass.__module__ in ("builtins", "difftex.stage"):
                continue
            try:
                folder = Path(inspect.getfile(klass)).resolve().parent
            except (OSError, TypeError):
                continue
            if folder not in folders:
                folders.append(folder)
        h = hashlib.sha256(key.encode())
        for folder in folders:
            for src in sorted(folder.glob("*.py")) + sorted((folder / "kernels").glob("*.cl")):
                try:
                    h.update(src.name.encode() + hashlib.sha256(src.read_bytes()).digest())
                except OSError:
                    pass
        _SOURCE_DIGESTS[key] = h.hexdigest()
    return _SOURCE_DIGESTS[key]


def stage_key(*, plugin: str, version: str, code: str, params: dict, seed: int, stage_id: str,
              inputs: dict[str, str], context: dict | None = None) -> str:
    """The cache key of one stage execution; ``context``: what else the results depend on
    (:meth:`difftex.stage.Stage.cache_context`, e.g. the OpenCL device)."""
    fields = {"format": FORMAT, "difftex": __version__, "plugin": plugin,
              "version": version, "code": code, "params": jsonable(params),
              "seed": seed, "stage_id": stage_id, "inputs": inputs}
    if context:
        fields["context"] = jsonable(context)
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


class StageCache:
    """Stores and retrieves ``{slot: artifact}`` dicts plus the stage's report record."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else default_cache_dir()

    def _dir(self, key: str) -> Path:
        return self.root / "stages" / key[:2] / key

    def load(self, key: str, outputs: dict[str, type]) -> tuple[dict[str, Any], dict] | None:
        """The cached outputs and record, or None when absent or damaged."""
        entry = self._dir(key)
        meta_path = entry / "entry.json"
        if not meta_path.exists():
            return None
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("format") != FORMAT or meta.get("key") != key:
                raise ValueError("format or key mismatch")
            artifacts = {}
            for slot in outputs:
                info = meta["outputs"][slot]
                cls = ARTIFACT_TYPES[info["kind"]]
                arrays = {}
                if info["arrays"]:
                    raw = (entry / info["arrays"]).read_bytes()
                    if hashlib.sha256(raw).hexdigest() != info["sha256"]:
                        raise ValueError(f"checksum mismatch for {slot}")
                    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
                        arrays = {name: npz[name] for name in npz.files}
                artifacts[slot] = cls.from_state(info["meta"], arrays)
            return artifacts, meta.get("record", {})
        except Exception as exc:  # corrupt entries are recomputed, never trusted
            log.warning("cache entry %s is damaged (%s); recomputing", key[:12], exc)
            shutil.rmtree(entry, ignore_errors=True)
            return None

    def store(self, key: str, artifacts: dict[str, Artifact], record: dict) -> None:
        """Write an entry atomically; failures only cost the cache, never the run."""
        final = self._dir(key)
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key[:12]}.", dir=final.parent))
        except OSError as exc:
            log.warning("cannot write the stage cache at %s (%s)", self.root, exc)
            return
        try:
            outputs = {}
            for slot, artifact in artifacts.items():
                meta, arrays = artifact.to_state()
                info = {"kind": artifact.kind, "meta": jsonable(meta), "arrays": None,
                        "sha256": None}
                if arrays:
                    buf = io.BytesIO()
                    np.savez(buf, **arrays)
                    raw = buf.getvalue()
                    name = f"{slot}.npz"
                    (tmp / name).write_bytes(raw)
                    info["arrays"] = name
                    info["sha256"] = hashlib.sha256(raw).hexdigest()
                outputs[slot] = info
            entry = {"format": FORMAT, "key": key, "outputs": outputs, "record": jsonable(record)}
            (tmp / "entry.json").write_text(json.dumps(entry))
            try:
                os.rename(tmp, final)
            except OSError:  # another run stored the same key first: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except Exception as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            log.warning("could not cache stage outputs (%s)", exc)
