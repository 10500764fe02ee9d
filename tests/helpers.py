"""Helpers for tests: tiny capture directories written with numpy and OpenCV."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml


def write_capture(root: Path, n_frames: int = 4, size=(64, 48), seed: int = 0,
                  orientations: bool = True, camera: bool = True, extra_frames=None) -> Path:
    """A capture of ``n_frames`` random 8-bit PNG frames; returns its directory."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    w, h = size
    frames = []
    for i in range(n_frames):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        name = f"frames/{i:04d}.png"
        cv2.imwrite(str(root / name), img)
        entry = {"image": name, "time": float(i) * 0.5}
        if orientations:
            entry["orientation"] = [1.0, 0.0, 0.0, 0.0]
        frames.append(entry)
    for entry in extra_frames or []:
        frames.append(entry)
    doc = {"difftex_capture": 1, "reference": 0, "frames": frames}
    if camera:
        doc["camera"] = {"width": w, "height": h, "fx": 60.0, "fy": 60.0,
                         "cx": w / 2 - 0.5, "cy": h / 2 - 0.5}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


def line_of(text: str, needle: str) -> int:
    """1-based line number of the first line containing ``needle``."""
    for n, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return n
    raise AssertionError(f"{needle!r} not in text")


def textured_images(n: int, size=(96, 72), seed: int = 0) -> list:
    """``n`` distinct 8-bit BGR pictures with structure (blurred noise), for photo and video
    sources: pure noise would not survive a video codec."""
    rng = np.random.default_rng(seed)
    w, h = size
    out = []
    for _ in range(n):
        noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        out.append(cv2.GaussianBlur(noise, (0, 0), 1.5))
    return out


def save_photo(path: Path, bgr, exif_tags: dict | None = None, ifd_tags: dict | None = None):
    """Write ``bgr`` as a photo (format by suffix, through Pillow) with EXIF: ``exif_tags`` in
    IFD0, ``ifd_tags`` in the Exif sub-IFD (where phones put FocalLength and friends); keys
    are numeric tags (difftex.importer.exif.TAG_*)."""
    from PIL import Image
    ex = Image.Exif()
    for tag, value in (exif_tags or {}).items():
        ex[tag] = value
    if ifd_tags:
        from difftex.importer import exif as exif_mod
        sub = ex.get_ifd(exif_mod.TAG_EXIF_IFD)
        for tag, value in ifd_tags.items():
            sub[tag] = value
    Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1])).save(path, exif=ex)


def write_video(path: Path, frames, fourcc: str = "MJPG", fps: float = 10.0) -> Path:
    """A video of ``frames`` (BGR uint8) through OpenCV; MJPG in .avi works in opencv-headless."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), fourcc
    for f in frames:
        writer.write(f)
    writer.release()
    return Path(path)
