"""``run --capture`` takes a video as it takes a photo folder; a folder of no known photos is
refused with what it holds and what is taken (issue 17)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import textured_images, write_video

from difftex.api import resolve_capture
from difftex.cli import main
from difftex.importer import PHOTO_SUFFIXES

REPO = Path(__file__).resolve().parent.parent
PIPELINE = str(REPO / "pipelines" / "fast.yaml")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(root))
    return root


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("difftex: error: "), err
    return err[0]


def test_a_video_is_imported_into_the_cache_keyed_by_content(tmp_path, cache):
    video = write_video(tmp_path / "clip.avi", textured_images(16, seed=5))
    cap = resolve_capture(video)
    assert cap.root.parent == cache / "imports"
    assert 2 <= len(cap.frames) <= 16
    first = [(f.path.name, f.path.stat().st_ino) for f in cap.frames]
    # the same bytes under another name: the same import, reused (not written again)
    again = resolve_capture(shutil.copy(video, tmp_path / "renamed.avi"))
    assert again.root == cap.root
    assert [(f.path.name, f.path.stat().st_ino) for f in again.frames] == first
    # other content: another import
    other = resolve_capture(write_video(tmp_path / "clip2.avi", textured_images(16, seed=6)))
    assert other.root != cap.root and other.root.parent == cache / "imports"


def test_an_edited_cached_video_import_is_imported_again(tmp_path, cache, caplog):
    video = write_video(tmp_path / "clip.avi", textured_images(16, seed=5))
    cap = resolve_capture(video)
    cv2.imwrite(str(cap.frames[0].path), np.zeros((72, 96, 3), np.uint8))
    again = resolve_capture(video)
    assert again.root == cap.root
    assert cv2.imread(str(again.frames[0].path)).any()  # re-imported, not the edited frame
    assert "stale or damaged" in caplog.text


@pytest.mark.parametrize("suffix", [".ppm", ".pgm", ".pnm", ".bmp", ".webp"])
def test_a_folder_of_netpbm_bmp_or_webp_photos_is_a_capture(tmp_path, cache, suffix):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, img in enumerate(textured_images(3, seed=7)):
        cv2.imwrite(str(folder / f"p{i}{suffix}"), img[:, :, 0] if suffix == ".pgm" else img)
    assert suffix in PHOTO_SUFFIXES
    cap = resolve_capture(folder)
    assert cap.root.parent == cache / "imports" and len(cap.frames) == 3
    assert all(f.path.suffix == ".png" for f in cap.frames)  # converted to a frame format
    if suffix in (".ppm", ".pnm", ".bmp"):  # lossless: pixel-identical
        assert np.array_equal(
            cv2.imread(str(cap.frames[0].path)), cv2.imread(str(folder / f"p0{suffix}"))
        )


def test_run_on_a_folder_of_unknown_files_names_them_and_what_is_taken(tmp_path, cache, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    for name in ("a.raw", "b.raw", "notes.txt"):
        (folder / name).write_bytes(b"x")
    assert main(["run", PIPELINE, "--capture", str(folder), "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys)
    assert ".raw, .txt" in line and ".ppm" in line and ".jpg" in line
    assert "difftex import" not in line  # the import would refuse it too
    assert main(["import", str(folder), "--out", str(tmp_path / "o2")]) == 2
    line = one_line_error(capsys)
    assert "no photos" in line and ".raw, .txt" in line and ".ppm" in line
    assert not (tmp_path / "o").exists() and not (tmp_path / "o2").exists()


def test_run_on_a_file_that_is_no_video_is_one_line(tmp_path, cache, capsys):
    (tmp_path / "a.txt").write_text("x")
    assert (
        main(["run", PIPELINE, "--capture", str(tmp_path / "a.txt"), "--out", str(tmp_path / "o")])
        == 2
    )
    line = one_line_error(capsys)
    assert "not a .txt file" in line and ".mp4" in line


def test_a_missing_capture_still_says_not_found(tmp_path, cache, capsys):
    assert (
        main(
            ["run", PIPELINE, "--capture", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o")]
        )
        == 2
    )
    assert "video file not found" in one_line_error(capsys)
