"""Capture loading (DESIGN.md section 2): paths, quaternions, corrupt frames, truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import yaml
from helpers import line_of, write_capture

from difftex.capture import open_capture
from difftex.errors import CaptureError


def rewrite(root, edit):
    doc = yaml.safe_load((root / "capture.yaml").read_text())
    edit(doc)
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return (root / "capture.yaml").read_text()


def test_loads_frames_camera_and_orientation(tmp_path):
    root = write_capture(tmp_path / "c", n_frames=3)
    rewrite(root, lambda d: d["frames"][1].update(orientation=[2.0, 0, 0, 0]))
    cap = open_capture(root)
    assert (cap.width, cap.height, cap.bit_depth) == (64, 48, 8)
    assert cap.usable == [0, 1, 2]
    assert np.allclose(cap.frames[1].orientation, [1, 0, 0, 0])  # normalised
    img = cap.load(2)
    raw = cv2.imread(str(root / "frames/0002.png"))
    assert img.dtype == np.float32 and np.allclose(img * 255, raw, atol=1e-3)
    assert cap.intrinsics().fx == 60.0


def test_default_intrinsics_use_the_documented_field_of_view(tmp_path):
    cap = open_capture(write_capture(tmp_path / "c", camera=False))
    k = cap.intrinsics()
    assert math.isclose(2 * math.degrees(math.atan(32 / k.fx)), 66.0)
    assert (k.cx, k.cy) == (31.5, 23.5)


@pytest.mark.parametrize("path", ["../outside.png", "/etc/passwd.png", "frames/../../x.png"])
def test_paths_that_leave_the_capture_are_refused(tmp_path, path):
    root = write_capture(tmp_path / "c")
    text = rewrite(root, lambda d: d["frames"][1].update(image=path))
    with pytest.raises(CaptureError, match="leaves the capture") as info:
        open_capture(root)
    assert info.value.line == line_of(text, path)


def test_symlink_leaving_the_capture_is_refused(tmp_path):
    root = write_capture(tmp_path / "c")
    outside = tmp_path / "secret.png"
    cv2.imwrite(str(outside), np.zeros((48, 64, 3), np.uint8))
    (root / "frames" / "link.png").symlink_to(outside)
    rewrite(root, lambda d: d["frames"][1].update(image="frames/link.png"))
    with pytest.raises(CaptureError, match="leaves the capture"):
        open_capture(root)


@pytest.mark.parametrize(
    "q, needle",
    [
        ([0, 0, 0, 0], "zero quaternion"),
        ([1, float("nan"), 0, 0], "non-finite"),
        ([1, 0, 0], "four numbers"),
    ],
)
def test_bad_quaternions_name_the_frame(tmp_path, q, needle):
    root = write_capture(tmp_path / "c")
    rewrite(root, lambda d: d["frames"][2].update(orientation=q))
    with pytest.raises(CaptureError, match=needle) as info:
        open_capture(root)
    assert "frames[2].orientation" in str(info.value)


def test_truncated_and_odd_frames_are_marked_unusable(tmp_path):
    root = write_capture(tmp_path / "c", n_frames=6)
    data = (root / "frames/0001.png").read_bytes()
    (root / "frames/0001.png").write_bytes(data[: len(data) // 2])
    cv2.imwrite(str(root / "frames/0002.jpg"), np.full((48, 64, 3), 128, np.uint8))
    jpg = (root / "frames/0002.jpg").read_bytes()
    (root / "frames/0002.jpg").write_bytes(jpg[:-200])
    (root / "frames/0003.png").write_bytes(b"")
    cv2.imwrite(str(root / "frames/0004.png"), np.zeros((40, 64, 3), np.uint8))
    cv2.imwrite(str(root / "frames/0005.png"), np.zeros((48, 64), np.uint8))
    rewrite(root, lambda d: d["frames"][2].update(image="frames/0002.jpg"))
    cap = open_capture(root)
    assert "truncated PNG" in cap.unusable[1]
    assert "truncated JPEG" in cap.unusable[2]
    assert "empty" in cap.unusable[3]
    img, reason = cap.try_load(4)
    assert img is None and "64x40" in reason
    img, reason = cap.try_load(5)
    assert img is None and "grey" in reason
    assert cap.usable == [0]


def test_corrupt_reference_is_an_error(tmp_path):
    root = write_capture(tmp_path / "c")
    (root / "frames/0000.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(CaptureError, match="reference frame is unusable"):
        open_capture(root)


def test_missing_capture_yaml_and_bad_version(tmp_path):
    with pytest.raises(CaptureError, match="no capture.yaml"):
        open_capture(tmp_path)
    root = write_capture(tmp_path / "c")
    text = rewrite(root, lambda d: d.update(difftex_capture=9))
    with pytest.raises(CaptureError, match="unsupported capture version 9") as info:
        open_capture(root)
    assert info.value.line == line_of(text, "difftex_capture")


def test_camera_size_must_match_frames(tmp_path):
    root = write_capture(tmp_path / "c")
    rewrite(root, lambda d: d["camera"].update(width=100))
    with pytest.raises(CaptureError, match="camera is 100x48"):
        open_capture(root)


def test_truth_is_parsed(tmp_path):
    root = write_capture(tmp_path / "c", n_frames=2)
    gt = root / "ground_truth"
    gt.mkdir()
    cv2.imwrite(str(gt / "diffuse_reference.png"), np.full((48, 64, 3), 77, np.uint8))
    truth = {
        "difftex_truth": 1,
        "diffuse_reference": "diffuse_reference.png",
        "material_corners": [[1, 2], [30, 2], [30, 20], [1, 20]],
        "frames": [{"homography": np.eye(3).tolist()}, {"homography": np.eye(3).tolist()}],
    }
    (gt / "truth.yaml").write_text(yaml.safe_dump(truth))
    cap = open_capture(root)
    assert cap.truth.material_corners.shape == (4, 2)
    assert np.allclose(cap.truth.load("diffuse_reference"), 77 / 255)
    assert len(cap.truth.homographies) == 2
