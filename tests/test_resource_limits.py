"""Resource limits: decompression bombs are refused from their headers before any decoding,
the pixel budget is configurable (``DIFFTEX_PIXEL_BUDGET``, ``open_capture(pixel_budget=)``),
and a 200-frame capture costs about the memory of a 13-frame one (the selector keeps 30).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

import difftex.imageio as imageio
from difftex.capture import open_capture
from difftex.cli import main
from difftex.errors import CaptureError, FrameError
from difftex.imageio import DEFAULT_PIXEL_BUDGET, PIXEL_BUDGET_ENV, read_image

REPO = Path(__file__).resolve().parent.parent


def _chunk(kind: bytes, body: bytes) -> bytes:
    return (
        struct.pack(">I", len(body))
        + kind
        + body
        + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    )


def png_bomb(width: int, height: int) -> bytes:
    """A PNG header promising ``width`` x ``height`` RGB pixels (a few hundred bytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(b"\0" * 10000, 9))
        + _chunk(b"IEND", b"")
    )


def jpeg_bomb(width: int, height: int) -> bytes:
    sof = struct.pack(">HBHHB", 17, 8, height, width, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    return (
        b"\xff\xd8" + b"\xff\xc0" + sof + b"\xff\xda\x00\x0c\x03\x01\x00\x02\x11\x03\x11"
        b"\x00\x3f\x00" + b"\x00" * 64 + b"\xff\xd9"
    )


def tiff_bomb(width: int, height: int, big: bool = False) -> bytes:
    if big:  # BigTIFF: 16-byte header, 8-byte counts and values
        entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (277, 3, 1, 3)]
        ifd = (
            struct.pack("<Q", len(entries))
            + b"".join(struct.pack("<HHQQ", *e) for e in entries)
            + struct.pack("<Q", 0)
        )
        return b"II+\x00" + struct.pack("<HHQ", 8, 0, 16) + ifd
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (277, 3, 1, 3)]
    ifd = (
        struct.pack("<H", len(entries))
        + b"".join(struct.pack("<HHII", *e) for e in entries)
        + struct.pack("<I", 0)
    )
    return b"II*\x00" + struct.pack("<I", 8) + ifd


def exr_bomb(width: int, height: int) -> bytes:
    def attribute(name: bytes, kind: bytes, value: bytes) -> bytes:
        return name + b"\0" + kind + b"\0" + struct.pack("<i", len(value)) + value

    window = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    return (
        b"\x76\x2f\x31\x01"
        + struct.pack("<I", 2)
        + attribute(
            b"channels", b"chlist", b"R\0" + struct.pack("<iBBBBii", 1, 0, 0, 0, 0, 1, 1) + b"\0"
        )
        + attribute(b"compression", b"compression", b"\0")
        + attribute(b"dataWindow", b"box2i", window)
        + attribute(b"displayWindow", b"box2i", window)
        + b"\0"
    )


BOMBS = {".png": png_bomb, ".jpg": jpeg_bomb, ".tif": tiff_bomb, ".exr": exr_bomb}


@pytest.fixture()
def no_decoding(monkeypatch):
    """Fail the test if anything reaches the decoder."""

    def refuse(*args, **kwargs):
        raise AssertionError("cv2.imdecode was called on a frame over the pixel budget")

    monkeypatch.setattr(imageio.cv2, "imdecode", refuse)


@pytest.mark.parametrize("suffix", list(BOMBS))
def test_bombs_are_refused_from_their_header(tmp_path, suffix, no_decoding):
    path = tmp_path / f"bomb{suffix}"
    path.write_bytes(BOMBS[suffix](60_000, 40_000))
    assert path.stat().st_size < 20_000
    with pytest.raises(
        FrameError,
        match=r"image of 60000x40000 pixels exceeds the pixel "
        rf"budget of {DEFAULT_PIXEL_BUDGET}",
    ):
        read_image(path)


def test_bigtiff_and_sizes_within_the_budget(tmp_path, no_decoding):
    path = tmp_path / "big.tif"
    path.write_bytes(tiff_bomb(70_000, 70_000, big=True))
    with pytest.raises(FrameError, match="70000x70000"):
        read_image(path)
    for suffix, make in BOMBS.items():
        data = make(4000, 3000)
        imageio.check_container(data, tmp_path / f"ok{suffix}")  # 12 Mpx: allowed
        with pytest.raises(FrameError, match="exceeds the pixel budget of 11999999"):
            imageio.check_container(data, tmp_path / f"ok{suffix}", pixel_budget=11_999_999)


def small_capture(sim_capture: Path, dst: Path) -> tuple[Path, dict]:
    shutil.copytree(sim_capture, dst)
    shutil.rmtree(dst / "ground_truth")
    return dst, yaml.safe_load((dst / "capture.yaml").read_text())


def test_a_bomb_among_the_frames_is_dropped_and_as_reference_refused(
    sim_capture, tmp_path, monkeypatch
):
    root, doc = small_capture(sim_capture, tmp_path / "cap")
    (root / "frames" / "bomb.png").write_bytes(png_bomb(50_000, 50_000))
    doc["frames"][3]["image"] = "frames/bomb.png"
    (root / "capture.yaml").write_text(yaml.safe_dump(doc))
    capture = open_capture(root)
    assert "exceeds the pixel budget" in capture.unusable[3]
    assert capture.try_load(3)[0] is None
    doc["reference"] = 3
    (root / "capture.yaml").write_text(yaml.safe_dump(doc))
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(
            [
                "run",
                str(REPO / "pipelines" / "numpy.yaml"),
                "--capture",
                str(root),
                "--out",
                str(tmp_path / "out"),
            ]
        )
    assert rc == 2
    assert err.getvalue().strip() == (
        f"difftex: error: {root / 'frames' / 'bomb.png'}: the reference frame is unusable: "
        f"image of 50000x50000 pixels exceeds the pixel budget of {DEFAULT_PIXEL_BUDGET}; "
        f"repair it or choose another frame as 'reference' in capture.yaml"
    )


def test_the_budget_is_configurable(sim_capture, tmp_path, monkeypatch):
    root, doc = small_capture(sim_capture, tmp_path / "cap")
    pixels = 320 * 240
    assert not open_capture(root).unusable
    capture = open_capture(root, pixel_budget=pixels)  # the parameter
    assert capture.pixel_budget == pixels and not capture.unusable
    with pytest.raises(
        CaptureError,
        match="reference frame is unusable: image of 320x240 "
        "pixels exceeds the pixel budget of 76799",
    ):
        open_capture(root, pixel_budget=pixels - 1)
    monkeypatch.setenv(PIXEL_BUDGET_ENV, str(pixels))  # the environment
    assert open_capture(root).pixel_budget == pixels
    monkeypatch.setenv(PIXEL_BUDGET_ENV, "76_799")
    with pytest.raises(CaptureError, match="exceeds the pixel budget of 76799"):
        open_capture(root)
    for bad in ("lots", "-5", "0"):
        monkeypatch.setenv(PIXEL_BUDGET_ENV, bad)
        with pytest.raises(FrameError, match=rf"{PIXEL_BUDGET_ENV}=.* is not a positive integer"):
            open_capture(root)


def test_the_budget_through_the_command_line(sim_capture, tmp_path):
    root, _ = small_capture(sim_capture, tmp_path / "cap")
    env = {**os.environ, "DIFFTEX_CACHE_DIR": str(tmp_path / "cache"), PIXEL_BUDGET_ENV: "1000"}
    proc = subprocess.run(
        [sys.executable, "-m", "difftex", "validate", str(root / "capture.yaml")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().endswith(
        "exceeds the pixel budget of 1000; repair it or choose "
        "another frame as 'reference' in capture.yaml"
    )
    env[PIXEL_BUDGET_ENV] = "many"
    proc = subprocess.run(
        [sys.executable, "-m", "difftex", "validate", str(root / "capture.yaml")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stderr.startswith(
        f"difftex: error: {PIXEL_BUDGET_ENV}: {PIXEL_BUDGET_ENV}='many' is not a positive"
    )


def many_frames(sim_capture: Path, dst: Path, total: int) -> Path:
    """``total`` frames: the 13 simulated ones, then copies of the other 12 (hard links) with
    orientations turned a little about the vertical, so the selector sees distinct views."""
    root, doc = small_capture(sim_capture, dst)
    frames = doc["frames"]
    for n in range(len(frames), total):
        source = frames[1 + n % 12]
        name = f"frames/copy-{n:04d}.png"
        os.link(root / source["image"], root / name)
        w, x, y, z = source["orientation"]
        half = 0.002 * n
        c, s = np.cos(half), np.sin(half)  # q_z(angle) * q
        turned = [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]
        frames.append({"image": name, "time": 0.1 * n, "orientation": [float(v) for v in turned]})
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


def peak_rss_mb(argv: list[str], env: dict) -> tuple[int, float, str]:
    """Exit status and peak RSS (MB) of ``argv`` run as the only child of a fresh wrapper
    (``RUSAGE_CHILDREN`` is the largest of all children ever waited for)."""
    wrapper = (
        "import json, resource, subprocess, sys; p = subprocess.run(sys.argv[1:], "
        "capture_output=True, text=True); print(json.dumps([p.returncode, "
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, p.stderr]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", wrapper, *argv], capture_output=True, text=True, env=env, timeout=600
    )
    rc, kb, err = json.loads(proc.stdout)
    return rc, kb / 1024, err


@pytest.mark.slow
def test_memory_stays_bounded_with_200_frames(sim_capture, tmp_path):
    small = small_capture(sim_capture, tmp_path / "cap13")[0]
    large = many_frames(sim_capture, tmp_path / "cap200", 200)
    env = {**os.environ, "DIFFTEX_CACHE_DIR": str(tmp_path / "cache")}
    peaks = {}
    # the first run may compile the OpenCL kernels (PoCL caches them): warm up, unmeasured
    for name, capture in (("warm-up", small), ("13", small), ("200", large)):
        out = tmp_path / f"out{name}"
        rc, peaks[name], err = peak_rss_mb(
            [
                sys.executable,
                "-m",
                "difftex",
                "-q",
                "run",
                str(REPO / "pipelines" / "default.yaml"),
                "--capture",
                str(capture),
                "--out",
                str(out),
                "--no-cache",
                "--no-debug",
            ],
            env,
        )
        assert rc == 0, err
        if name == "warm-up":
            continue
        report = json.loads((out / "report.json").read_text())
        assert report["frames"]["total"] == int(name)
        assert len(report["frames"]["selected"]) == min(30, int(name))
        assert (out / "texture.png").is_file()
    print(f"\npeak RSS: 13 frames {peaks['13']:.0f} MB, 200 frames {peaks['200']:.0f} MB")
    assert peaks["200"] < 1.5 * peaks["13"], peaks
