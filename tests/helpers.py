"""Helpers for tests: tiny capture directories written with numpy and OpenCV."""

from __future__ import annotations

import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex import geometry as quat
from difftex.hooks import STOP_ENV


def write_capture(
    root: Path,
    n_frames: int = 4,
    size=(64, 48),
    seed: int = 0,
    orientations: bool = True,
    camera: bool = True,
    extra_frames=None,
) -> Path:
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
        doc["camera"] = {
            "width": w,
            "height": h,
            "fx": 60.0,
            "fy": 60.0,
            "cx": w / 2 - 0.5,
            "cy": h / 2 - 0.5,
        }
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


# ------------------------------------------------- difftex runs in a subprocess (runs killed,
# resumed and run at the same time: test_interrupted_runs.py, test_concurrent_runs.py)

REPO = Path(__file__).resolve().parent.parent
PIPELINE = REPO / "pipelines" / "default.yaml"
#: the mark of tests that stop and kill runs and read their state from /proc
needs_posix_proc = pytest.mark.skipif(
    not hasattr(signal, "SIGSTOP") or not Path("/proc/self/stat").exists(),
    reason="needs POSIX signals and /proc (Linux)",
)


class Run:
    """``python -m difftex run`` in a subprocess whose stderr is read line by line."""

    def __init__(
        self, capture: Path, out: Path, cache: Path, *extra: str, stop_at: str | None = None
    ):
        env = {**os.environ, "DIFFTEX_CACHE_DIR": str(cache)}
        env.pop(STOP_ENV, None)
        if stop_at:
            env[STOP_ENV] = stop_at
        self.started = time.perf_counter()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "difftex",
                "run",
                str(PIPELINE),
                "--capture",
                str(capture),
                "--out",
                str(out),
                "--no-debug",
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, pattern: str, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            self.seen.append(line)
            if re.search(pattern, line):
                return
        self.proc.kill()
        raise AssertionError(f"run never logged {pattern!r}: {''.join(self.seen)}")

    def stopped(self, timeout: float = 30) -> bool:
        """True once the process is in the stopped state (SIGSTOP taken)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            state = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            if state in ("T", "t"):
                return True
            time.sleep(0.02)
        return False

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=60)

    def finish(self, timeout: float = 300) -> tuple[int, str, float]:
        """Exit status, all of stderr, seconds from start to exit."""
        self.proc.stdout.read()
        rc = self.proc.wait(timeout=timeout)
        seconds = time.perf_counter() - self.started
        while (line := self.lines.get(timeout=timeout)) is not None:
            self.seen.append(line)
        return rc, "".join(self.seen), seconds


def without_timings(value):
    """The report minus what differs between identical runs: durations and cache flags (and
    the record of report.html, which shows the durations)."""
    if isinstance(value, dict):
        return {
            k: without_timings(v)
            for k, v in value.items()
            if k not in ("cached", "report.html") and "seconds" not in k
        }
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


# ------------------------------------------------- imports of phone photos, videos and sensor logs
# (test_importer.py, test_import_end_to_end.py)

#: degrees of noise :func:`log_samples` adds to each orientation
NOISE_DEG = 0.3
#: the local time :func:`exif_for` counts its seconds from
T0 = datetime(2024, 5, 1, 10, 0, 0)


def noisy(q, rng, sigma_deg=NOISE_DEG):
    axis = rng.normal(size=3)
    return quat.multiply(quat.about_axis(axis, math.radians(rng.normal(0, sigma_deg))), q)


def log_samples(times, orientations, rng, rate=50.0, pad=1.0, noise_deg=NOISE_DEG):
    """A sensor log along the frames' true orientations (slerp between them), plus noise."""
    t = np.arange(times[0] - pad, times[-1] + pad, 1.0 / rate)
    qs = []
    for ti in t:
        k = int(np.clip(np.searchsorted(times, ti, side="right") - 1, 0, len(times) - 2))
        frac = float(np.clip((ti - times[k]) / (times[k + 1] - times[k]), 0, 1))
        qs.append(noisy(quat.slerp(orientations[k], orientations[k + 1], frac), rng, noise_deg))
    return t, np.array(qs)


def write_android_log(path, t_seconds, qs, clock_start_ns=7_200_000_000_000):
    lines = ["timestamp_ns,x,y,z,w"]
    for t, (w, x, y, z) in zip(t_seconds, qs):
        lines.append(f"{clock_start_ns + int(round(t * 1e9))},{x:.8f},{y:.8f},{z:.8f},{w:.8f}")
    Path(path).write_text("\n".join(lines) + "\n")


def exif_for(
    seconds: float | None = None,
    orientation: int | None = None,
    f35=None,
    offset: str | None = None,
    **tags,
):
    """A Pillow ``Image.Exif``: the time ``seconds`` after :data:`T0`, the orientation, the
    35 mm focal length, the UTC offset and any other tags named as in difftex.importer.exif."""
    from PIL import Image

    from difftex.importer import exif as exif_mod

    ex = Image.Exif()
    if orientation is not None:
        ex[exif_mod.TAG_ORIENTATION] = orientation
    sub = ex.get_ifd(exif_mod.TAG_EXIF_IFD)
    if seconds is not None:
        when = T0 + timedelta(seconds=seconds)
        sub[exif_mod.TAG_DATETIME_ORIGINAL] = when.strftime("%Y:%m:%d %H:%M:%S")
        sub[exif_mod.TAG_SUBSEC_TIME_ORIGINAL] = f"{when.microsecond // 1000:03d}"
    if offset is not None:
        sub[exif_mod.TAG_OFFSET_TIME_ORIGINAL] = offset
    if f35 is not None:
        sub[exif_mod.TAG_FOCAL_LENGTH_35MM] = f35
    for tag, value in tags.items():
        sub[getattr(exif_mod, tag)] = value
    return ex


def save_exif_photo(path, bgr, ex=None, **kwargs):
    """Write ``bgr`` through Pillow with the ``Image.Exif`` ``ex`` (see :func:`exif_for`);
    ``kwargs`` go to ``Image.save`` (``quality=95``)."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1]))
    img.save(path, exif=ex if ex is not None else Image.Exif(), **kwargs)


# ------------------------------------------------- damaged picture files (test_corrupt_frames.py,
# test_jpeg_desync.py)


def entropy_span(jpeg: bytes) -> tuple[int, int]:
    """Byte range of the (first) scan's entropy-coded data."""
    sos = jpeg.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(jpeg[sos + 2 : sos + 4], "big")
    return start, len(jpeg) - 2


def flip_run(data: bytes, position: int, length: int = 16) -> bytes:
    damaged = bytearray(data)
    for k in range(position, position + length):
        damaged[k] ^= 0xFF
    return bytes(damaged)


# ------------------------------------------------- OpenCL (test_opencl.py, test_cache_integrity.py)

#: the smallest kernel: doubles a float buffer in place
DOUBLE = "__kernel void twice(__global float *a) { a[get_global_id(0)] *= 2.0f; }"


def render_or_refuse(scene: str, sets: dict, cache_dir: str | None) -> str:
    """A bench renderer (``DIFFTEX_RENDERER=helpers:render_or_refuse``) that hands back the
    capture named by ``DIFFTEX_TEST_CAPTURE`` and fails like a crashing renderer on any scene
    whose path names two_materials."""
    if "two_materials" in scene:
        raise RuntimeError("the renderer crashed on this scene")
    return os.environ["DIFFTEX_TEST_CAPTURE"]
