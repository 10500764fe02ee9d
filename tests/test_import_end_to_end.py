"""Imported captures (photo folders, videos, sensor logs) run to the same texture as the
simulated capture they were made from (issue 7: texture_mse within 10 %)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import exif_for, log_samples, save_exif_photo, write_android_log, write_video

import difftex
from difftex import geometry as quat
from difftex import metrics
from difftex.capture import open_capture
from difftex.importer import import_source

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
PIPELINE = Path(__file__).resolve().parents[1] / "pipelines" / "default.yaml"
# Keep every frame that passes the NCC threshold: with 13 frames, the best-20 % rule keeps 3,
# and which 3 can flip on a JPEG rounding, which would test the ranking, not the import.
KEEP_ALL = ["score.fraction=1.0"]


@pytest.fixture(scope="module")
def original(sim_capture, tmp_path_factory):
    cap = open_capture(sim_capture)
    out = tmp_path_factory.mktemp("original") / "run"
    report = difftex.run(
        PIPELINE, capture=sim_capture, out=out, overrides=KEEP_ALL, use_cache=False
    )
    truth_texture = cap.truth.load("diffuse_texture")
    frames = [cap.load_raw(i) for i in range(len(cap.frames))]
    orientations = [quat.normalize(q) for q in cap.truth.orientations_true]
    times = [f.time for f in cap.frames]
    return {
        "mse": texture_mse(out, truth_texture),
        "mse_aligned": texture_mse_aligned(out, truth_texture),
        "corners": np.asarray(report["corners"]),
        "truth": truth_texture,
        "frames": frames,
        "orientations": orientations,
        "times": times,
    }


def texture_mse(out: Path, truth) -> float:
    texture = cv2.imread(str(out / "texture.png")).astype(np.float32) / 255
    return metrics.texture_mse(texture, truth)


def texture_mse_aligned(out: Path, truth) -> float:
    texture = cv2.imread(str(out / "texture.png")).astype(np.float32) / 255
    return metrics.texture_mse_aligned(texture, truth)


def check(original, capture, tmp_path):
    """The import loses nothing: its texture is no worse than the original's by more than 10 %
    (texture_mse), reads the same after alignment (texture_mse_aligned within 10 %: colours,
    tone, frames) and its corners lie within 1 px of the original's.

    texture_mse alone is one-sided: at 320x240 it mostly measures where the corners fall to a
    fraction of a pixel. The JPEG import's corners were 0.19 px from the truth against the
    original's 0.45 px, which gave it texture_mse 19.4 against 22.5 with texture_mse_aligned
    4.31 against 4.23."""
    report = difftex.run(
        PIPELINE, capture=capture, out=tmp_path / "run", overrides=KEEP_ALL, use_cache=False
    )
    mse = texture_mse(tmp_path / "run", original["truth"])
    assert mse <= 1.10 * original["mse"], (mse, original["mse"])
    aligned = texture_mse_aligned(tmp_path / "run", original["truth"])
    assert abs(aligned - original["mse_aligned"]) <= 0.10 * original["mse_aligned"], (
        aligned,
        original["mse_aligned"],
    )
    moved = np.linalg.norm(np.asarray(report["corners"]) - original["corners"], axis=1)
    assert moved.max() < 1.0, moved


def android_log(tmp_path, original, times, seed=3):
    rng = np.random.default_rng(seed)
    t_log, q_log = log_samples(times, original["orientations"], rng, pad=1.2)
    write_android_log(tmp_path / "rv.csv", t_log - t_log[0], q_log)
    return tmp_path / "rv.csv", float(-t_log[0])


def test_png_folder_without_orientation(original, tmp_path):
    """PNGs carry no capture time, so no log can be synchronised: selection falls back."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, img in enumerate(original["frames"]):
        cv2.imwrite(str(folder / f"IMG_{i:04d}.png"), img)
    import_source(folder, tmp_path / "cap", reference=0)
    assert all(f.orientation is None for f in open_capture(tmp_path / "cap").frames)
    check(original, tmp_path / "cap", tmp_path)


def test_jpeg_folder_with_exif_and_sensor_log(original, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, (img, t) in enumerate(zip(original["frames"], original["times"])):
        # high quality, no chroma subsampling: this checks the import, not JPEG's losses
        save_exif_photo(
            folder / f"DSC_{i:03d}.jpg", img, exif_for(t, f35=26), quality=98, subsampling=0
        )
    log, offset = android_log(tmp_path, original, original["times"])
    import_source(folder, tmp_path / "cap", log=log, time_offset=offset, reference=0)
    check(original, tmp_path / "cap", tmp_path)


def test_video_with_sensor_log(original, tmp_path):
    fps = 2.0
    times = [i / fps for i in range(len(original["frames"]))]
    write_video(tmp_path / "sweep.avi", original["frames"], "FFV1", fps=fps)  # lossless
    log, offset = android_log(tmp_path, original, times)
    import_source(
        tmp_path / "sweep.avi",
        tmp_path / "cap",
        log=log,
        time_offset=offset,
        count=len(times),
        reference=0,
    )
    assert len(open_capture(tmp_path / "cap").frames) == len(times)
    check(original, tmp_path / "cap", tmp_path)


def test_folder_of_photos_runs_directly_as_capture(original, tmp_path, monkeypatch):
    """`difftex run --capture my_photos/`: three photos, no EXIF, no log."""
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "three"
    folder.mkdir()
    for i in (0, 4, 8):
        cv2.imwrite(str(folder / f"p{i}.png"), original["frames"][i])
    before = sorted(p.name for p in folder.iterdir())
    report = difftex.run(
        PIPELINE, capture=folder, out=tmp_path / "run", overrides=["score.min_frames=2"]
    )
    assert (tmp_path / "run" / "texture.png").exists()
    assert report["frames"]["total"] == 3
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing written there
