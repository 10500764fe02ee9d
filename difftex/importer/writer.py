"""Writing an imported capture directory (DESIGN.md section 2) so that it is never half-made.

Policy: ``out`` must be absent or an empty directory; with ``overwrite`` it may also hold a
previous ``difftex import`` (capture.yaml marked by the importer, plus frames/, nothing else),
which is replaced. Everything is built in a hidden staging folder beside ``out`` and renamed
into place last, so a killed import leaves no capture.yaml that points at missing frames, and two
imports racing for one cache entry cannot mix their files.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from .. import __version__
from ..capture import CAPTURE_FILE
from ..errors import OutputError
from ..imageio import dir_mode, encode_image, write_atomic
from .formats import IMPORT_FORMAT

IMPORTER_MARK = "difftex import"


def _previous_import(out: Path) -> bool:
    entries = {p.name for p in out.iterdir()}
    if CAPTURE_FILE not in entries or not entries <= {CAPTURE_FILE, "frames"}:
        return False
    try:
        doc = yaml.safe_load((out / CAPTURE_FILE).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False
    meta = doc.get("metadata") if isinstance(doc, dict) else None
    importer = meta.get("importer") if isinstance(meta, dict) else None
    return isinstance(importer, dict) and importer.get("tool") == IMPORTER_MARK


def check_out(out: Path, overwrite: bool = False, source: Path | None = None) -> None:
    """Raise :class:`OutputError` unless ``out`` may receive an import."""
    if source is not None:
        src = source.resolve()
        dst = out.resolve()
        if dst == src or (src.is_dir() and dst in src.parents):
            raise OutputError(
                "the output directory is, or contains, the source",
                out,
                fix="choose an --out outside the photo folder",
            )
    if not out.exists():
        return
    if not out.is_dir():
        raise OutputError(
            "the output path exists and is not a directory", out, fix="choose another --out"
        )
    if not any(out.iterdir()):
        return
    if overwrite and _previous_import(out):
        return
    if overwrite:
        raise OutputError(
            "the output directory holds files that are not a difftex import",
            out,
            fix="choose an empty or new --out",
        )
    raise OutputError(
        "the output directory is not empty",
        out,
        fix="choose a new --out, or pass --overwrite to replace a previous import",
    )


class CaptureWriter:
    """Stage frames and capture.yaml, then :meth:`commit` them into ``out`` in one rename."""

    def __init__(self, out: str | Path, *, overwrite: bool = False, source: Path | None = None):
        self.out = Path(out)
        self.overwrite = overwrite
        check_out(self.out, overwrite, source)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.stage = Path(
            tempfile.mkdtemp(prefix=f".{self.out.name}.importing-", dir=self.out.parent)
        )
        os.chmod(self.stage, dir_mode())  # mkdtemp's 0700 would hide the capture
        (self.stage / "frames").mkdir()
        self.scratch = self.stage / ".scratch"
        self.link_fallbacks = 0

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()

    def frame_path(self, name: str) -> Path:
        return self.stage / "frames" / name

    def copy(self, src: Path, name: str) -> str:
        shutil.copyfile(src, self.frame_path(name))
        return f"frames/{name}"

    def link(self, src: Path, name: str) -> str:
        """A hard link (a symlink would leave the capture and be refused); copy if impossible."""
        try:
            os.link(src, self.frame_path(name))
        except OSError as exc:
            if exc.errno not in (
                errno.EXDEV,
                errno.EPERM,
                errno.EMLINK,
                errno.ENOTSUP,
                errno.EACCES,
            ):
                raise
            self.link_fallbacks += 1
            shutil.copyfile(src, self.frame_path(name))
        return f"frames/{name}"

    def write_image(self, image: np.ndarray, name: str) -> str:
        write_atomic(self.frame_path(name), encode_image(image, Path(name).suffix))
        return f"frames/{name}"

    def move(self, src: Path, name: str) -> str:
        os.replace(src, self.frame_path(name))
        return f"frames/{name}"

    def scratch_dir(self) -> Path:
        self.scratch.mkdir(exist_ok=True)
        return self.scratch

    def commit(self, doc: dict) -> Path:
        """Write capture.yaml and move the staged capture to ``out``; returns ``out``."""
        if self.scratch.exists():
            shutil.rmtree(self.scratch)
        text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)
        write_atomic(self.stage / CAPTURE_FILE, text.encode("utf-8"))
        old = None
        if self.out.exists():
            check_out(self.out, self.overwrite)  # still acceptable now?
            if any(self.out.iterdir()):
                old = self.out.with_name(f".{self.out.name}.replaced-{os.getpid()}")
                os.replace(self.out, old)
            else:
                self.out.rmdir()
        try:
            os.replace(self.stage, self.out)
        except OSError as exc:
            if old is not None:
                os.replace(old, self.out)
            self.abort()
            raise OutputError(
                f"cannot move the import into place: {exc.strerror}",
                self.out,
                fix="choose another --out",
            ) from None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)


def importer_stamp() -> dict:
    return {"tool": IMPORTER_MARK, "version": __version__, "format": IMPORT_FORMAT}


def _round(values, digits: int = 9) -> list:
    return [round(float(v), digits) for v in values]


def capture_document(
    frames: list[dict], reference: int, camera: dict | None, metadata: dict
) -> dict:
    """capture.yaml as a dict. ``frames``: dicts with image, optional time and orientation."""
    doc: dict = {"difftex_capture": 1}
    if camera is not None:
        doc["camera"] = {
            "width": int(camera["width"]),
            "height": int(camera["height"]),
            **{k: round(float(camera[k]), 4) for k in ("fx", "fy", "cx", "cy")},
        }
    doc["reference"] = int(reference)
    entries = []
    for frame in frames:
        entry = {"image": frame["image"]}
        if frame.get("time") is not None:
            entry["time"] = round(float(frame["time"]), 6)
        if frame.get("orientation") is not None:
            entry["orientation"] = _round(frame["orientation"])
        entries.append(entry)
    doc["frames"] = entries
    doc["metadata"] = {"importer": importer_stamp(), **metadata}
    return doc
