"""NCC scoring keeps well-aligned frames and drops a frame misaligned by a few pixels."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Alignment
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import warp_to_reference
from difftex.plugins.score.ncc import GlareRule, NccScorer, choose_frames, masked_ncc, score_frames
from difftex.stage import StageContext

W, H = 320, 240


def texture(seed=2, size=(500, 400)) -> np.ndarray:
    """Multi-scale grey noise, tinted: enough structure that a few pixels of misalignment
    decorrelate it."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size[1], size[0], 3), np.float32)
    for sigma, amp in ((1.5, 1.0), (4, 1.0), (10, 1.0)):
        noise = rng.random((size[1], size[0])).astype(np.float32)
        img += amp * (cv2.GaussianBlur(noise, (0, 0), sigma)[..., None] - 0.5) * sigma
    tint = np.array([0.9, 1.0, 1.1], np.float32)
    return np.clip(0.5 + img * (0.15 / img.std()) * tint, 0, 1)


def view(tex, A):
    return cv2.warpPerspective(tex, A, (W, H), borderMode=cv2.BORDER_REFLECT)


def highlight(img, centre, radius=12, amp=0.5):
    yy, xx = np.mgrid[:H, :W]
    blob = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * radius**2))
    return np.clip(img + amp * blob[..., None], 0, 1).astype(np.float32)


def write_capture(root: Path, images: list, reference: int = 0) -> Path:
    (root / "frames").mkdir(parents=True, exist_ok=True)
    frames = []
    for k, img in enumerate(images):
        name = f"frames/{k:04d}.png"
        cv2.imwrite(str(root / name), np.clip(np.rint(img * 255), 0, 255).astype(np.uint8))
        frames.append({"image": name})
    doc = {"difftex_capture": 1, "reference": reference, "frames": frames}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


A_REF = np.array([[1.0, 0, -80], [0, 1.0, -70], [0, 0, 1]])
SHIFT_8PX = np.array([[1, 0, 8.0], [0, 1, 0], [0, 0, 1]])


def frame_transform(k: int) -> np.ndarray:
    a = 0.02 * k
    return np.array(
        [[1 + a, 0.03 * np.sin(k), -80 - 5 * k], [-0.02 * k, 1 - a / 2, -60], [1e-5 * k, 0, 1]]
    )


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Reference + 5 frames; frames 1-4 get their true homography, frame 5 one shifted 8 px."""
    tex = texture()
    images = [highlight(view(tex, A_REF), (100, 80))]
    truth = {0: np.eye(3)}
    for k in range(1, 6):
        images.append(highlight(view(tex, frame_transform(k)), (60 + 40 * k, 150)))
        truth[k] = A_REF @ np.linalg.inv(frame_transform(k))
    homographies = dict(truth)
    homographies[5] = SHIFT_8PX @ truth[5]
    capture = open_capture(write_capture(tmp_path_factory.mktemp("scorer"), images))
    return capture, Alignment(homographies=homographies)


def run_scorer(capture, alignment, **params):
    ctx = StageContext(stage_id="score", params=NccScorer.defaults() | params, seed=0)
    return NccScorer().run(ctx, capture=capture, alignment=alignment)["scores"], ctx


def test_masked_ncc_ignores_pixels_outside_the_mask():
    rng = np.random.default_rng(0)
    a = rng.random((50, 60))
    b = 2 * a + 1
    valid = np.ones_like(a, bool)
    valid[:, 40:] = False
    b[:, 40:] = rng.random((50, 20))  # garbage where there is no data
    assert masked_ncc(a, b, valid) == pytest.approx(1.0, abs=1e-12)
    assert masked_ncc(a, b) < 0.95
    assert masked_ncc(a, -a, valid) == pytest.approx(-1.0, abs=1e-12)
    assert np.isnan(masked_ncc(a, np.ones_like(a), valid))
    assert np.isnan(masked_ncc(a, b, np.zeros_like(valid)))


def test_warp_to_reference_marks_only_fully_covered_pixels_valid():
    img = np.random.default_rng(1).random((40, 50, 3)).astype(np.float32)
    shift = np.array([[1, 0, 10.5], [0, 1, 0], [0, 0, 1]])
    warped, valid = warp_to_reference(img, shift, (80, 40))
    cols = np.nonzero(valid.all(axis=0))[0]
    assert cols.min() == 11 and cols.max() == 59  # 10.5 + 49 = 59.5
    assert not valid[:, :11].any() and not valid[:, 60:].any()
    assert np.allclose(warped[:, 20], 0.5 * (img[:, 9] + img[:, 10]), atol=1e-2)


def test_misaligned_frame_is_dropped_and_aligned_ones_kept(scene):
    capture, alignment = scene
    scores, ctx = run_scorer(capture, alignment, fraction=1.0)
    assert scores.kept == [0, 1, 2, 3, 4]
    for k in range(1, 5):
        assert scores.ncc[k] > 0.9, (k, scores.ncc[k])
    assert scores.ncc[5] < 0.75
    assert scores.dropped[5] == f"ncc {scores.ncc[5]:.2f} below threshold 0.75"
    assert scores.ncc[0] == 1.0
    assert ctx.record["passing"] == 4
    json.dumps(scores.to_state()[0], allow_nan=False)
    json.dumps(ctx.record, allow_nan=False)


def test_best_fraction_with_min_frames(scene):
    capture, alignment = scene
    scores, _ = run_scorer(capture, alignment)  # 20% of 5 candidates = 1, min_frames 3
    passing = sorted((k for k in range(1, 5)), key=lambda k: -scores.ncc[k])
    assert scores.kept == sorted([0] + passing[:3])
    assert scores.dropped[passing[3]] == f"ncc {scores.ncc[passing[3]]:.2f} not in the best 20%"
    scores, _ = run_scorer(capture, alignment, min_frames=0, fraction=0.3)  # 1.5 rounds to 2
    assert scores.kept == sorted([0] + passing[:2])


def test_working_size_changes_ncc_little(scene):
    capture, alignment = scene
    full, _ = run_scorer(capture, alignment, working_size=None)
    small, _ = run_scorer(capture, alignment, working_size=160)
    for k in range(1, 5):
        assert abs(full.ncc[k] - small.ncc[k]) < 0.05
    direct = score_frames(
        capture.load(0), {1: capture.load(1)}, alignment.homographies, glare=GlareRule()
    )
    assert direct[1][0] == pytest.approx(full.ncc[1], abs=1e-9)


def test_when_nothing_passes_the_error_names_the_threshold_to_relax(scene):
    capture, alignment = scene
    with pytest.raises(StageError) as info:
        run_scorer(capture, alignment, threshold=0.999)
    message = str(info.value)
    assert "all 5 aligned frames were rejected" in message and "capture.yaml" in message
    best = float(message.split("(best ")[1].split(")")[0])
    assert 0.8 < best < 0.999
    suggested = float(message.split("--set score.threshold=")[1].split(",")[0])
    assert best - 0.1 < suggested < best


def test_frame_mapped_off_the_reference_is_dropped_for_overlap(scene):
    capture, alignment = scene
    far = Alignment(
        homographies={0: np.eye(3), 1: np.array([[1, 0, 5000.0], [0, 1, 0], [0, 0, 1]])}
    )
    with pytest.raises(StageError, match="all 1 aligned frames were rejected"):
        run_scorer(capture, far)
    near = Alignment(homographies={**far.homographies, 2: alignment.homographies[2]})
    scores, _ = run_scorer(capture, near)
    assert scores.dropped[1].startswith("overlap 0.00 of the reference below min_overlap")
    assert scores.kept == [0, 2]


def test_matcher_drops_are_not_scored(scene):
    capture, alignment = scene
    partial = Alignment(homographies=dict(alignment.homographies), dropped={2: "too few inliers"})
    scores, _ = run_scorer(capture, partial, fraction=1.0)
    assert 2 not in scores.ncc and 2 not in scores.kept and 2 not in scores.dropped


def test_choose_frames_rule():
    ncc = {0: 1.0, 1: 0.95, 2: 0.9, 3: 0.9, 4: 0.8, 5: 0.6, 6: float("nan")}
    kept, dropped = choose_frames(ncc, 0, fraction=0.2, threshold=0.75, min_frames=0)
    assert kept == [0, 1]  # round(0.2 * 6) = 1
    assert dropped[2] == "ncc 0.90 not in the best 20%"
    assert dropped[5] == "ncc 0.60 below threshold 0.75"
    assert dropped[6].startswith("ncc undefined")
    kept, _ = choose_frames(ncc, 0, fraction=0.2, threshold=0.75, min_frames=3)
    assert kept == [0, 1, 2, 3]  # tie at 0.9 broken by index
    kept, _ = choose_frames(ncc, 0, fraction=1.0, threshold=0.85, min_frames=0)
    assert kept == [0, 1, 2, 3]
    kept, dropped = choose_frames({0: 1.0}, 0, 0.2, 0.75, 3)
    assert kept == [0] and dropped == {}
