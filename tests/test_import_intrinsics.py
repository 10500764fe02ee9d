"""Intrinsics from EXIF focal lengths, the command line, or a hint saying what to pass.

A phone photo's EXIF FocalLength alone is millimetres on an unknown sensor: it becomes pixels
with the sensor size (FocalPlaneXResolution, or --sensor-width-mm), or through
FocalLengthIn35mmFilm / --focal-35mm (by the diagonal, 43.27 mm). Without any, the import says
so and names the option that would fix it (issue 17).
"""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import pytest
import yaml
from helpers import save_photo, textured_images, write_video
from PIL import TiffImagePlugin

from difftex.cli import main
from difftex.importer import exif as exif_mod

W, H = 96, 72
DIAGONAL = math.hypot(W, H)  # 120 px


def rational(value: float):
    return TiffImagePlugin.IFDRational(Fraction(value).limit_denominator(10000))


def photos(folder: Path, ifd_tags: dict | None = None) -> Path:
    folder.mkdir()
    for i, img in enumerate(textured_images(3, size=(W, H))):
        save_photo(folder / f"IMG_{i}.jpg", img, ifd_tags=ifd_tags)
    return folder


def run_import(tmp_path, source, *extra):
    out = tmp_path / "cap"
    rc = main(["import", str(source), "--out", str(out), *extra])
    doc = yaml.safe_load((out / "capture.yaml").read_text()) if rc == 0 else None
    return rc, doc


def test_focal_length_and_focal_plane_resolution_give_fx(tmp_path, capsys):
    # 15 px per mm on the sensor (unit 4 = mm) and a 4 mm lens: 60 px
    folder = photos(
        tmp_path / "p",
        {
            exif_mod.TAG_FOCAL_LENGTH: rational(4.0),
            exif_mod.TAG_FOCAL_PLANE_X_RESOLUTION: rational(15.0),
            exif_mod.TAG_FOCAL_PLANE_RESOLUTION_UNIT: 4,
        },
    )
    rc, doc = run_import(tmp_path, folder)
    assert rc == 0
    assert doc["camera"]["fx"] == pytest.approx(60.0)
    assert "FocalPlaneXResolution" in doc["metadata"]["camera_from"]
    assert "fx 60.0 px from EXIF" in capsys.readouterr().out


def test_focal_length_alone_gives_the_hint_and_sensor_width_fixes_it(tmp_path, capsys):
    folder = photos(tmp_path / "p", {exif_mod.TAG_FOCAL_LENGTH: rational(4.0)})
    rc, doc = run_import(tmp_path, folder)
    assert rc == 0 and "camera" not in doc
    out = capsys.readouterr().out
    assert "no intrinsics" in out and "FocalLength 4 mm" in out and "--sensor-width-mm" in out
    assert "--sensor-width-mm" in doc["metadata"]["camera_hint"]

    out_dir = tmp_path / "cap2"
    assert main(["import", str(folder), "--out", str(out_dir), "--sensor-width-mm", "6.4"]) == 0
    doc = yaml.safe_load((out_dir / "capture.yaml").read_text())
    assert doc["camera"]["fx"] == pytest.approx(4.0 * W / 6.4)  # 60 px
    assert "6.4 mm wide sensor" in doc["metadata"]["camera_from"]
    assert "camera_hint" not in doc["metadata"]


def test_35mm_equivalent_from_exif_is_by_the_diagonal(tmp_path):
    folder = photos(tmp_path / "p", {exif_mod.TAG_FOCAL_LENGTH_35MM: 26})
    rc, doc = run_import(tmp_path, folder)
    assert rc == 0
    assert doc["camera"]["fx"] == pytest.approx(26 * DIAGONAL / math.hypot(36, 24))
    assert "FocalLengthIn35mmFilm 26" in doc["metadata"]["camera_from"]


def test_focal_35mm_option_overrides_exif_and_works_for_videos(tmp_path):
    folder = photos(tmp_path / "p", {exif_mod.TAG_FOCAL_LENGTH_35MM: 26})
    rc, doc = run_import(tmp_path, folder, "--focal-35mm", "52")
    assert rc == 0 and doc["camera"]["fx"] == pytest.approx(52 * DIAGONAL / math.hypot(36, 24))
    assert doc["metadata"]["camera_from"] == "--focal-35mm 52 mm"

    video = write_video(tmp_path / "clip.avi", textured_images(12, size=(W, H), seed=2))
    out = tmp_path / "vid"
    assert (
        main(["import", str(video), "--out", str(out), "--count", "4", "--focal-35mm", "26"]) == 0
    )
    doc = yaml.safe_load((out / "capture.yaml").read_text())
    assert doc["camera"]["fx"] == pytest.approx(26 * DIAGONAL / math.hypot(36, 24))


def test_a_video_without_intrinsics_names_the_options(tmp_path, capsys):
    video = write_video(tmp_path / "clip.avi", textured_images(12, size=(W, H), seed=2))
    rc, doc = run_import(tmp_path, video, "--count", "4")
    assert rc == 0 and "camera" not in doc
    out = capsys.readouterr().out
    assert "no intrinsics" in out and "--focal-35mm" in out and "--hfov" in out


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--focal-35mm", "0.5"], "is not a focal length"),
        (["--focal-35mm", "nan"], "is not a focal length"),
        (["--focal-35mm", "26", "--hfov", "60"], "both given"),
    ],
)
def test_bad_focal_options_are_one_line_exit_2(tmp_path, capsys, extra, words):
    folder = photos(tmp_path / "p")
    rc, _ = run_import(tmp_path, folder, *extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("difftex: error: ")
    assert words in err[0]
    assert not (tmp_path / "cap").exists()
