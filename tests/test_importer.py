"""difftex import: photo folders, videos and orientation logs -> capture format v1.

Inputs are built from the simulated capture (``sim_capture``): its frames become JPEG/PNG photos
with EXIF written by Pillow, videos encoded by OpenCV, and sensor logs holding its true
orientations plus noise and a clock offset. Imported orientations must match the truth within
that noise, and order, reference and intrinsics must be the ones the inputs imply.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
from dataclasses import dataclass
from datetime import timedelta, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from helpers import (
    NOISE_DEG,
    T0,
    exif_for,
    log_samples,
    save_exif_photo,
    write_android_log,
    write_video,
)
from PIL import Image, ImageOps

from difftex import geometry as quat
from difftex.capture import open_capture
from difftex.errors import CaptureError, DifftexError, OutputError
from difftex.importer import cli as import_cli
from difftex.importer import exif as exif_mod
from difftex.importer import folder_has_images, import_folder, import_source, read_log, synchronise
from difftex.importer.assemble import view_direction
from difftex.importer.orientation_logs import IOS_TO_ENU
from difftex.importer.video import sharpness

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


@dataclass
class Source:
    images: list  # uint8 BGR frames of the simulated capture
    orientations: list  # true device -> world quaternions
    times: list  # seconds since the first frame
    pngs: list  # the capture's frame files


@pytest.fixture(scope="module")
def source(sim_capture) -> Source:
    cap = open_capture(sim_capture)
    truth = cap.truth.orientations_true if cap.truth else []
    images, orientations, times, pngs = [], [], [], []
    for f in cap.frames:
        images.append(cap.load_raw(f.index))
        q = truth[f.index] if f.index < len(truth) and truth[f.index] is not None else f.orientation
        orientations.append(quat.normalize(q))
        times.append(f.time if f.time is not None else 0.6 * f.index)
        pngs.append(f.path)
    assert all(img.dtype == np.uint8 for img in images)
    return Source(images, orientations, times, pngs)


# ---------------------------------------------------------------- helpers
def tilt_deg(q) -> float:
    return math.degrees(math.acos(np.clip(view_direction(q)[2], -1, 1)))


def angle_deg(a, b) -> float:
    return math.degrees(quat.angle_between(a, b))


def capture_yaml(out) -> dict:
    return yaml.safe_load((Path(out) / "capture.yaml").read_text())


def photo_folder(tmp_path, source, names, **exif_kwargs) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir()
    for name, img, t in zip(names, source.images, source.times):
        save_exif_photo(folder / name, img, exif_for(t, **exif_kwargs), quality=95)
    return folder


# ---------------------------------------------------------------- photo folders
def test_png_folder_without_exif_imports_pixel_identical_in_natural_name_order(tmp_path, source):
    folder = tmp_path / "pngs"
    folder.mkdir()
    for i, png in enumerate(source.pngs):  # IMG_2 must come before IMG_10
        (folder / f"IMG_{i + 1}.png").write_bytes(png.read_bytes())
    result = import_source(folder, tmp_path / "cap")
    cap = open_capture(tmp_path / "cap")
    assert len(cap.frames) == len(source.pngs)
    for frame, png in zip(cap.frames, source.pngs):
        assert frame.path.read_bytes() == png.read_bytes()
        assert frame.orientation is None and frame.time is None
    assert capture_yaml(tmp_path / "cap")["metadata"]["sources"][:3] == [
        "IMG_1.png",
        "IMG_2.png",
        "IMG_3.png",
    ]
    assert cap.camera is None and cap.reference == 0 and result.reference_name == "IMG_1.png"
    assert np.array_equal(cap.load_raw(4), source.images[4])


def test_jpeg_folder_orders_by_exif_time_and_takes_orientations_from_android_log(tmp_path, source):
    rng = np.random.default_rng(1)
    n = len(source.images)
    names = [f"DSC_{k:03d}.jpg" for k in rng.permutation(n)]  # name order != time order
    folder = photo_folder(tmp_path, source, names, f35=26)
    # the logger was started 1.7 s before the first photo; its clock is nanoseconds since boot
    t_log, q_log = log_samples(source.times, source.orientations, rng, pad=1.7)
    write_android_log(tmp_path / "rv.csv", t_log - t_log[0], q_log)
    offset = float(-t_log[0])  # log time since its start = frame time + 1.7 s
    assert offset == pytest.approx(1.7)
    result = import_source(folder, tmp_path / "cap", log=tmp_path / "rv.csv", time_offset=offset)
    cap = open_capture(tmp_path / "cap")
    doc = capture_yaml(tmp_path / "cap")
    assert doc["metadata"]["sources"] == names
    assert doc["metadata"]["orientation"]["sync"] == "relative"
    errors = [angle_deg(f.orientation, q) for f, q in zip(cap.frames, source.orientations)]
    assert max(errors) < 5 * NOISE_DEG, errors
    assert [f.time for f in cap.frames] == pytest.approx(source.times, abs=2e-3)
    # reference: the most fronto-parallel frame by the true orientations
    tilts = [tilt_deg(q) for q in source.orientations]
    assert tilts[cap.reference] - min(tilts) < 1.0
    assert result.oriented == n
    # intrinsics from the 35 mm equivalent focal length, by the diagonal
    f = 26 * math.hypot(cap.width, cap.height) / math.hypot(36, 24)
    assert cap.camera.fx == pytest.approx(f, rel=1e-4) and cap.camera.cx == cap.width / 2 - 0.5
    # without the offset the same log gives orientations 1.7 s off: clearly worse
    import_source(folder, tmp_path / "cap0", log=tmp_path / "rv.csv")
    wrong = [
        angle_deg(f.orientation, q)
        for f, q in zip(open_capture(tmp_path / "cap0").frames, source.orientations)
    ]
    assert np.mean(wrong) > 5 * np.mean(errors)


def test_epoch_log_is_matched_by_absolute_exif_time(tmp_path, source):
    rng = np.random.default_rng(2)
    folder = photo_folder(
        tmp_path, source, [f"p{i:02d}.jpg" for i in range(len(source.images))], offset="+02:00"
    )
    start = T0.replace(tzinfo=timezone(timedelta(hours=2))).timestamp()
    t_log, q_log = log_samples(source.times, source.orientations, rng, pad=3.0)
    lines = ["time,seconds_elapsed,qz,qy,qx,qw,roll,pitch,yaw"]  # Sensor Logger, epoch ns
    for t, (w, x, y, z) in zip(t_log, q_log):
        lines.append(
            f"{int(round((start + t) * 1e9))},{t - t_log[0]:.3f},{z:.8f},{y:.8f},"
            f"{x:.8f},{w:.8f},0,0,0"
        )
    (tmp_path / "Orientation.csv").write_text("\n".join(lines) + "\n")
    import_source(folder, tmp_path / "cap", log=tmp_path / "Orientation.csv")
    doc = capture_yaml(tmp_path / "cap")
    assert doc["metadata"]["orientation"]["sync"] == "epoch"
    errors = [angle_deg(f["orientation"], q) for f, q in zip(doc["frames"], source.orientations)]
    assert max(errors) < 5 * NOISE_DEG


def test_ios_coremotion_log_is_converted_to_enu(tmp_path, source):
    rng = np.random.default_rng(3)
    folder = photo_folder(tmp_path, source, [f"p{i:02d}.jpg" for i in range(len(source.images))])
    t_log, q_log = log_samples(source.times, source.orientations, rng)
    lines = [
        "loggingTime(txt),motionTimestamp_sinceReboot(s),motionQuaternionX(R),"
        "motionQuaternionY(R),motionQuaternionZ(R),motionQuaternionW(R),"
        "motionRotationRateX(rad/s),motionRotationRateY(rad/s),motionRotationRateZ(rad/s)"
    ]
    for t, q in zip(t_log, q_log):
        w, x, y, z = quat.multiply(quat.conjugate(IOS_TO_ENU), q)  # ENU -> north-west-up
        lines.append(
            f"2024-05-01 10:00:00.000 +0200,{90000 + t:.4f},{x:.8f},{y:.8f},{z:.8f},"
            f"{w:.8f},0.3,0.2,0.1"
        )
    (tmp_path / "sensorlog.csv").write_text("\n".join(lines) + "\n")
    import_source(
        folder, tmp_path / "cap", log=tmp_path / "sensorlog.csv", time_offset=float(-t_log[0])
    )
    cap = open_capture(tmp_path / "cap")
    errors = [angle_deg(f.orientation, q) for f, q in zip(cap.frames, source.orientations)]
    assert max(errors) < 5 * NOISE_DEG


def test_ios_attitude_of_a_phone_flat_with_its_top_to_north_is_the_enu_identity():
    # CoreMotion x-north-z-vertical: device y (top) along reference x, device x (right) along
    # reference -y (east): a -90 degree turn about z. In ENU that pose is the identity.
    q_ios = quat.about_axis([0, 0, 1], -math.pi / 2)
    q_enu = quat.multiply(IOS_TO_ENU, q_ios)
    assert angle_deg(q_enu, [1, 0, 0, 0]) < 1e-9
    # and the screen of a phone flat on its back faces the sky: R @ z = up
    assert np.allclose(view_direction(q_enu), [0, 0, 1])


def test_three_photos_without_exif_or_log_import_without_camera_or_orientation(tmp_path, source):
    folder = tmp_path / "plain"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"shot{i}.jpg"), source.images[i])
    result = import_source(folder, tmp_path / "cap")
    doc = capture_yaml(tmp_path / "cap")
    assert "camera" not in doc and doc["reference"] == 0
    assert all("orientation" not in f and "time" not in f for f in doc["frames"])
    cap = open_capture(tmp_path / "cap")
    assert len(cap.frames) == 3 and result.oriented == 0
    assert cap.intrinsics().fx == pytest.approx((cap.width / 2) / math.tan(math.radians(66.0) / 2))


def test_unreadable_and_odd_sized_photos_are_named_and_skipped(tmp_path, source, caplog):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"good{i}.png"), source.images[i])
    (folder / "garbage.jpg").write_bytes(b"this is not a jpeg")
    (folder / "cut.png").write_bytes((folder / "good0.png").read_bytes()[:500])
    cv2.imwrite(str(folder / "small.png"), source.images[0][:100, :100])
    (folder / "notes.txt").write_text("not a photo, ignored")
    (folder / "._good0.png").write_bytes(b"macOS resource fork, hidden, ignored")
    with caplog.at_level(logging.WARNING, logger="difftex.importer"):
        result = import_source(folder, tmp_path / "cap")
    assert result.frames == 3
    assert set(result.skipped) == {"garbage.jpg", "cut.png", "small.png"}
    assert "truncated PNG" in result.skipped["cut.png"]
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    for name in ("garbage.jpg", "cut.png", "small.png"):
        assert name in warning
    assert capture_yaml(tmp_path / "cap")["metadata"]["skipped"] == result.skipped


def test_empty_or_unreadable_folders_are_capture_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CaptureError, match="no photos") as err:
        import_source(empty, tmp_path / "cap")
    assert err.value.path == str(empty) and err.value.fix
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "a.jpg").write_bytes(b"nope")
    with pytest.raises(CaptureError, match="none of the 1 photos"):
        import_source(bad, tmp_path / "cap")
    assert not (tmp_path / "cap").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".cap")]  # no staging left


def test_exif_orientation_is_applied_like_pillow(tmp_path, source):
    folder = tmp_path / "rotated"
    folder.mkdir()
    img = source.images[0][:64, :96]
    for o in range(1, 9):
        save_exif_photo(folder / f"o{o}.png", img, exif_for(o, orientation=o))
    # orientations 5-8 are portrait, 1-4 landscape: import each group separately
    for group, size in (((1, 2, 3, 4), (96, 64)), ((5, 6, 7, 8), (64, 96))):
        sub = tmp_path / f"g{group[0]}"
        sub.mkdir()
        for o in group:
            (sub / f"o{o}.png").write_bytes((folder / f"o{o}.png").read_bytes())
        import_source(sub, tmp_path / f"cap{group[0]}")
        cap = open_capture(tmp_path / f"cap{group[0]}")
        assert (cap.width, cap.height) == size
        for frame, o in zip(cap.frames, group):
            expected = np.asarray(ImageOps.exif_transpose(Image.open(sub / f"o{o}.png")))
            assert np.array_equal(cap.load_raw(frame.index)[:, :, ::-1], expected), o
        converted = capture_yaml(tmp_path / f"cap{group[0]}")["metadata"].get("converted", {})
        assert set(converted) == {f"o{o}.png" for o in group if o != 1}


def test_reference_by_index_or_file_name_and_bad_reference(tmp_path, source):
    folder = photo_folder(tmp_path, source, [f"p{i:02d}.jpg" for i in range(len(source.images))])
    assert import_source(folder, tmp_path / "a", reference=4).reference == 4
    assert capture_yaml(tmp_path / "a")["reference"] == 4
    r = import_source(folder, tmp_path / "b", reference="p07")
    assert r.reference == 7 and r.reference_name == "p07.jpg"
    with pytest.raises(CaptureError, match="out of range"):
        import_source(folder, tmp_path / "c", reference=99)
    with pytest.raises(CaptureError, match="names no imported frame"):
        import_source(folder, tmp_path / "d", reference="IMG_0000.jpg")


def test_out_must_be_new_or_empty_and_overwrite_replaces_only_an_import(tmp_path, source):
    folder = tmp_path / "pngs"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), source.images[i])
    out = tmp_path / "out"
    out.mkdir()
    import_source(folder, out)  # an empty directory is fine
    with pytest.raises(OutputError, match="not empty"):
        import_source(folder, out)
    cv2.imwrite(str(folder / "2.png"), source.images[2])
    assert import_source(folder, out, overwrite=True).frames == 3
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(OutputError, match="not a difftex import"):
        import_source(folder, foreign, overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "precious"
    with pytest.raises(OutputError):
        import_source(folder, folder)


def test_link_mode_hard_links_the_photos(tmp_path, source):
    folder = tmp_path / "pngs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), source.images[0])
    import_source(folder, tmp_path / "cap", link=True)
    frame = open_capture(tmp_path / "cap").frames[0].path
    assert os.path.samefile(frame, folder / "a.png")


def test_focal_length_from_focal_plane_resolution_and_sensor_width():
    info = exif_mod.PhotoInfo(
        focal_mm=4.0, focal_plane_xres=1000.0, focal_plane_unit=4, pixel_x_dimension=4000
    )
    f, how = exif_mod.focal_length_px(info, 1000, 750, stored_width=1000)
    assert f == pytest.approx(4.0 * 1000.0 * 1000 / 4000) and "FocalPlane" in how
    f, _ = exif_mod.focal_length_px(info, 750, 1000, stored_width=1000, sensor_width_mm=8.0)
    assert f == pytest.approx(4.0 * 1000 / 8.0)
    assert exif_mod.focal_length_px(exif_mod.PhotoInfo(), 10, 10, 10) == (None, None)


def test_heic_photos_when_pillow_heif_is_installed(tmp_path, source):
    pillow_heif = pytest.importorskip("pillow_heif")
    pillow_heif.register_heif_opener()  # so that Pillow can write the test's HEIC files
    folder = tmp_path / "heic"
    folder.mkdir()
    for i in range(2):
        save_exif_photo(
            folder / f"h{i}.heic", source.images[i], exif_for(i * 0.5, f35=24), quality=95
        )
    result = import_source(folder, tmp_path / "cap")
    cap = open_capture(tmp_path / "cap")
    assert result.frames == 2 and cap.frames[0].path.suffix == ".png"
    assert cap.camera is not None and cap.frames[1].time == pytest.approx(0.5)
    assert np.abs(cap.load(0) - source.images[0] / 255.0).mean() < 0.03  # lossy, but the image


# ---------------------------------------------------------------- videos
def test_video_keeps_the_sharpest_frame_per_window_and_skips_blurred_and_duplicates(
    tmp_path, source
):
    rng = np.random.default_rng(4)
    imgs = source.images[:10]
    blur = [cv2.GaussianBlur(im, (0, 0), 4) for im in imgs]
    video, expect = [], []
    for k, (sharp, soft) in enumerate(zip(imgs, blur)):
        if k == 3:  # a window with only blurred frames: dropped
            video += [soft, soft, soft, soft]
        elif k == 6:  # the phone rests: a repeat of window 5's frame
            video += [imgs[5]] * 4
        else:  # the sharp frame hides between blurred ones
            window = [soft, soft, soft, soft]
            window[int(rng.integers(4))] = sharp
            video += window
            expect.append(k)
    write_video(tmp_path / "v.avi", video, "FFV1")  # lossless, so frames compare exactly
    # the true path passes each window's orientation at its centre; the log started 0.35 s
    # before the video, so a frame at video time t is at log time t + 0.35
    times = [0.4 * k + 0.15 for k in range(10)]
    t_log, q_log = log_samples(times, source.orientations[:10], rng, rate=100, pad=0.5)
    write_android_log(tmp_path / "rv.csv", t_log - t_log[0], q_log)
    result = import_source(
        tmp_path / "v.avi",
        tmp_path / "cap",
        count=10,
        log=tmp_path / "rv.csv",
        time_offset=float(-t_log[0]),
    )
    cap = open_capture(tmp_path / "cap")
    meta = capture_yaml(tmp_path / "cap")["metadata"]
    assert len(cap.frames) == len(expect) == result.frames
    for frame, k in zip(cap.frames, expect):
        assert np.array_equal(cap.load_raw(frame.index), imgs[k]), k
    assert [video_index // 4 for video_index in meta["video"]["blurred"]] == [3]
    assert [video_index // 4 for video_index in meta["video"]["duplicates"]] == [6]
    for frame, _ in zip(cap.frames, expect):
        idx = meta["sources"][frame.index]
        assert frame.time == pytest.approx(idx / 10.0, abs=1e-6)
        # the true orientation at the frame's time, by the same path the log follows
        j = int(np.clip(np.searchsorted(times, frame.time, side="right") - 1, 0, 8))
        frac = float(np.clip((frame.time - times[j]) / (times[j + 1] - times[j]), 0, 1))
        truth = quat.slerp(source.orientations[j], source.orientations[j + 1], frac)
        assert angle_deg(frame.orientation, truth) < 5 * NOISE_DEG


def test_mp4_video_sampled_at_a_rate(tmp_path, source):
    frames = [im for im in source.images[:6] for _ in range(5)]  # 3 s at 10 fps
    write_video(tmp_path / "v.mp4", frames, "mp4v")
    result = import_source(tmp_path / "v.mp4", tmp_path / "cap", fps=2.0)
    cap = open_capture(tmp_path / "cap")
    assert result.frames == 6 and cap.camera is None
    for frame, k in zip(cap.frames, range(6)):
        err = np.abs(cap.load(frame.index) - source.images[k] / 255.0).mean()
        assert err < 0.03, (k, err)  # mp4v is lossy, but it is this frame
        assert 0.5 * k - 1e-6 <= frame.time < 0.5 * (k + 1)
    hfov = import_source(tmp_path / "v.mp4", tmp_path / "cap2", count=3, hfov=60.0)
    assert hfov.frames == 3 and hfov.camera["fx"] == pytest.approx(
        (cap.width / 2) / math.tan(math.radians(30))
    )


def test_sharpness_falls_with_blur(source):
    img = source.images[1]
    s = [sharpness(cv2.GaussianBlur(img, (0, 0), sigma)) for sigma in (0.5, 1.5, 4.0)]
    assert sharpness(img) > s[0] > s[1] > s[2] and s[2] < 0.2 * sharpness(img)


def test_video_errors(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(CaptureError, match="cannot open the video"):
        import_source(tmp_path / "broken.mp4", tmp_path / "cap")
    with pytest.raises(CaptureError, match="unknown source type"):
        (tmp_path / "x.gif").write_bytes(b"GIF89a")
        import_source(tmp_path / "x.gif", tmp_path / "cap")


# ---------------------------------------------------------------- orientation logs
def example_trajectory(t):
    """The trajectory every docs/examples/*.csv holds (in ENU): yaw 10 deg/s, tilt 15 deg/s."""
    return quat.multiply(
        quat.about_axis([0, 0, 1], math.radians(10.0 * t)),
        quat.about_axis([1, 0, 0], math.radians(15.0 * t)),
    )


@pytest.mark.parametrize(
    "name,fmt,epoch",
    [
        ("android_rotation_vector.csv", "android", False),
        ("android_headerless_xyz.csv", "android", False),
        ("sensor_logger_orientation.csv", "android", True),
        ("ios_sensorlog.csv", "ios", False),
        ("ios_coremotion_attitude.csv", "ios", True),
    ],
)
def test_documented_example_logs_read_as_the_same_enu_trajectory(name, fmt, epoch):
    lg = read_log(EXAMPLES / name)
    assert lg.format == fmt and lg.epoch == epoch and len(lg.times) == 41
    assert lg.interval == pytest.approx(0.05, abs=1e-6)
    for t in (0.0, 0.5, 1.234, 2.0):
        q = lg.at(lg.times[0] + t)
        assert angle_deg(q, example_trajectory(t)) < 0.01, (name, t)


def test_log_time_units_from_header_or_interval(tmp_path):
    q = "0,0,0,1"
    (tmp_path / "ms.csv").write_text(
        "time(ms),x,y,z,w\n" + "".join(f"{1000 + 20 * i},{q}\n" for i in range(5))
    )
    assert read_log(tmp_path / "ms.csv").interval == pytest.approx(0.02)
    (tmp_path / "us.csv").write_text(
        "t,x,y,z,w\n" + "".join(f"{10_000_000 + 5000 * i},{q}\n" for i in range(5))
    )
    assert read_log(tmp_path / "us.csv").interval == pytest.approx(0.005)


def test_bad_logs_name_the_file_and_the_fix(tmp_path):
    acc = tmp_path / "accelerometer.csv"
    acc.write_text("timestamp,x,y,z\n" + "".join(f"{i * 0.01},0.1,0.2,9.81\n" for i in range(9)))
    with pytest.raises(CaptureError, match="rotation vectors") as err:
        read_log(acc)
    assert err.value.path == str(acc) and "docs/import.md" in err.value.fix
    euler = tmp_path / "euler.csv"
    euler.write_text("time,roll,pitch,yaw\n0,1,2,3\n1,1,2,3\n")
    with pytest.raises(CaptureError, match="quaternion columns"):
        read_log(euler)
    with pytest.raises(CaptureError, match="not found"):
        read_log(tmp_path / "missing.csv")
    wide = tmp_path / "wide.csv"
    wide.write_text("0,1,2,3,4,5\n1,1,2,3,4,5\n")
    with pytest.raises(CaptureError, match="4 or 5 columns"):
        read_log(wide)


def test_log_outside_the_frames_is_an_error_that_suggests_the_offset(tmp_path):
    write_android_log(tmp_path / "rv.csv", np.arange(0, 2, 0.02), [[1, 0, 0, 0]] * 100)
    lg = read_log(tmp_path / "rv.csv")
    with pytest.raises(CaptureError, match="time-offset"):
        synchronise(lg, [10.0, 11.0], None)
    result = synchronise(lg, [10.0, 11.0, 30.0], None, time_offset=-9.5)
    assert result.orientations[2] is None and result.info["matched"] == 2


def test_slerp_and_sign_continuity():
    a = np.array([1.0, 0, 0, 0])
    b = quat.about_axis([0, 0, 1], math.pi / 2)
    mid = quat.slerp(a, -b, 0.5)  # -b is the same rotation: still the short way
    assert angle_deg(mid, quat.about_axis([0, 0, 1], math.pi / 4)) < 1e-9
    flipped = quat.make_continuous(np.array([a, -a, a]))
    assert np.all(flipped @ a > 0)
    m = quat.quaternion_to_rotation(b)
    assert np.allclose(m @ [1, 0, 0], [0, 1, 0])  # +90 about z: east -> north
    assert angle_deg(quat.from_matrix(m), b) < 1e-9


# ---------------------------------------------------------------- implicit import and CLI
def test_folder_has_images(tmp_path, source):
    assert not folder_has_images(tmp_path / "missing")
    assert not folder_has_images(tmp_path)
    (tmp_path / "a.txt").write_text("x")
    assert not folder_has_images(tmp_path)
    cv2.imwrite(str(tmp_path / "a.JPG"), source.images[0])
    assert folder_has_images(tmp_path)
    (tmp_path / "capture.yaml").write_text("difftex_capture: 1\n")
    assert not folder_has_images(tmp_path)  # already a capture


def test_import_folder_caches_by_listing_and_never_writes_into_the_folder(
    tmp_path, source, monkeypatch
):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), source.images[i])
    before = sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir())
    first = import_folder(folder)
    assert first.parent == tmp_path / "cache" / "imports"
    assert len(open_capture(first).frames) == 3
    stamp = (first / "capture.yaml").stat().st_mtime_ns
    assert import_folder(folder) == first
    assert (first / "capture.yaml").stat().st_mtime_ns == stamp  # reused, not re-imported
    assert sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir()) == before
    cv2.imwrite(str(folder / "3.png"), source.images[3])
    second = import_folder(folder)
    assert second != first and len(open_capture(second).frames) == 4
    explicit = import_folder(folder, out=tmp_path / "mine")
    assert explicit == tmp_path / "mine" and (explicit / "capture.yaml").exists()


def test_cli_import_subcommand(tmp_path, source, capsys):
    parser = argparse.ArgumentParser(prog="difftex")
    import_cli.register(parser.add_subparsers(dest="command"))
    folder = photo_folder(
        tmp_path, source, [f"p{i:02d}.jpg" for i in range(len(source.images))], f35=28
    )
    t_log, q_log = log_samples(source.times, source.orientations, np.random.default_rng(5))
    write_android_log(tmp_path / "rv.csv", t_log - t_log[0], q_log)
    args = parser.parse_args(
        [
            "import",
            str(folder),
            "--out",
            str(tmp_path / "cap"),
            "--log",
            str(tmp_path / "rv.csv"),
            "--time-offset",
            str(-t_log[0]),
            "--reference",
            "p05.jpg",
            "--link",
        ]
    )
    assert args.func(args) == 0
    assert f"imported {len(source.images)} frames" in capsys.readouterr().out
    cap = open_capture(tmp_path / "cap")
    assert cap.reference == 5 and all(f.orientation is not None for f in cap.frames)
    args = parser.parse_args(["import", str(folder / "missing"), "--out", str(tmp_path / "x")])
    with pytest.raises(DifftexError):  # the difftex CLI turns this into exit code 2
        args.func(args)
