"""matcher.guided's flow rescue (plugins/align/rescue.py): a frame that SIFT cannot align and
no ECC candidate converges on is carried to its homography by flow tracks from the correlation
candidate, and refused when the sample's outline does not agree (repeated texture)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from difftex.artifacts import Selection
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import project_points
from difftex.plugins.align import guided
from difftex.plugins.align.ecc import EccRefiner
from difftex.plugins.align.guided import GuidedSiftMatcher
from difftex.plugins.align.matcher import SiftMatcher
from difftex.plugins.align.rescue import (
    FLOW_TRACKS,
    RescueReference,
    outline_agreement,
    outline_band,
    outline_sides,
    rescue_by_flow,
)
from difftex.stage import StageContext

#: the checker's squares (px): the texture repeats every 16 px in x and y
SQUARE = 8
SAMPLE_BOX = (120, 80, 360, 280)


def checker_view(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A grey 480x360 view of a checker sample on a flat table, slightly blurred, with noise;
    and the sample's mask."""
    yy, xx = np.mgrid[0:360, 0:480].astype(np.float32)
    x0, y0, x1, y1 = SAMPLE_BOX
    inside = (xx >= x0) & (xx < x1) & (yy >= y0) & (yy < y1)
    checker = 0.35 + 0.25 * ((np.floor(xx / SQUARE) + np.floor(yy / SQUARE)) % 2)
    image = np.where(inside, checker, np.float32(0.45)).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    noise = np.random.default_rng(seed).normal(0.0, 0.005, image.shape).astype(np.float32)
    return image + noise, inside


def shift(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def checker():
    reference, mask = checker_view(0)
    frame, _ = checker_view(1)  # the same view (true homography: the identity), other noise
    return frame, RescueReference.of(reference, mask)


def test_a_candidate_a_few_pixels_off_is_carried_onto_the_truth(checker):
    frame, reference = checker
    H, info, tracks = rescue_by_flow(frame, reference, shift(5.0, -3.0), 60.0, 0.15)
    assert H is not None, info
    assert info["flow_rescue"] == "aligned"
    corners = np.array([[120.0, 80], [359, 80], [359, 279], [120, 279]])
    assert np.abs(project_points(H, corners) - corners).max() < 0.1
    assert info["outline_agreement"] > 0.9
    # the tracks it returns are what the homography was fitted to (frame x, y, reference x, y)
    assert tracks.dtype == np.float32 and tracks.shape[1] == 4 and len(tracks) >= 30
    assert np.abs(project_points(H, tracks[:, :2]) - tracks[:, 2:]).max() < 0.5


@pytest.mark.parametrize("offset", [(16.0, 0.0), (0.0, 16.0), (16.0, 16.0), (32.0, 0.0)])
def test_a_candidate_one_period_off_is_refused_by_the_outline(checker, offset):
    """The tracks lock onto the checker a period away (as consistent as the right ones):
    only the outline tells."""
    frame, reference = checker
    H, info, tracks = rescue_by_flow(frame, reference, shift(*offset), 60.0, 0.15)
    assert H is None and tracks is None
    assert info["flow_rescue_tracks"] >= 100  # the tracks themselves agreed
    assert "outline does not agree" in info["flow_rescue"]
    assert info["outline_agreement"] < 0.1


def test_the_outline_is_judged_by_its_worst_side(checker):
    """Shifted along x by a period, the top and bottom sides still lie on the band (the whole
    band's NCC is 0.54); the left and right sides see the shift."""
    frame, reference = checker
    assert outline_agreement(frame, reference.grey, reference.sides, np.eye(3)) > 0.95
    assert outline_agreement(frame, reference.grey, reference.sides, shift(16.0, 0.0)) < 0.1
    _, mask = checker_view(0)
    band = outline_band(mask)
    sides = outline_sides(mask, band)
    assert set(np.unique(sides[band])) == {0, 1, 2, 3}
    assert np.all(sides[~band] == -1)
    # the left side's normal points left (2), the top side's up (3)
    assert sides[180, 120] == 2 and sides[80, 240] == 3 and sides[180, 359] == 0


def test_a_frame_off_the_reference_covers_too_little_outline(checker):
    frame, reference = checker
    assert np.isnan(outline_agreement(frame, reference.grey, reference.sides, shift(400.0, 0)))


def error_px(capture, i, H) -> float:
    """Largest distance (reference px) between H and the true homography at the corners of
    the sample's box."""
    mask = cv2.imread(str(capture.truth.root / "material_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    ys, xs = np.nonzero(mask)
    pts = np.array(
        [[xs.min(), ys.min()], [xs.max(), ys.min()], [xs.max(), ys.max()], [xs.min(), ys.max()]],
        np.float64,
    )
    true = np.asarray(capture.truth.homographies[i], np.float64)
    return float(np.abs(project_points(H, project_points(np.linalg.inv(true), pts)) - pts).max())


def test_the_guided_matcher_rescues_frames_that_nothing_else_aligns(sim_capture, monkeypatch):
    """SIFT failing on every frame and ECC converging on none (as on held-out wood in sun):
    the frames are aligned by the rescue to a fraction of a pixel, marked, carry their tracks,
    and the refinement keeps them."""
    capture = open_capture(sim_capture)

    def no_features(self, ctx, capture, selection):
        raise StageError("no features", path=capture.yaml_path)

    monkeypatch.setattr(SiftMatcher, "run", no_features)
    monkeypatch.setattr(guided, "best_candidate", lambda *args, **kwargs: None)
    selection = Selection(indices=list(range(len(capture.frames))))
    ctx = StageContext("align", GuidedSiftMatcher.defaults())
    alignment = GuidedSiftMatcher().run(ctx, capture=capture, selection=selection)["alignment"]
    rescued = [i for i, d in ctx.record["guided"].items() if d == "flow"]
    errors = []
    assert len(rescued) >= len(capture.frames) // 2, ctx.record["guided"]
    for key in rescued:
        i = int(key)
        assert i in alignment.aligned
        assert alignment.info[i]["support"] == FLOW_TRACKS
        assert alignment.info[i]["flow_rescue"] == "aligned"
        assert alignment.inliers[i].shape[1] == 4
        errors.append(error_px(capture, i, alignment.homographies[i]))
    # measured: 0.16-0.73 px at the sample box's corners, median 0.27
    assert np.median(errors) < 0.35 and max(errors) < 1.0, errors
    refined = EccRefiner().run(
        StageContext("refine", EccRefiner.defaults()), capture=capture, alignment=alignment
    )["alignment"]
    assert all(int(k) in refined.aligned for k in rescued)
    # ECC converges on this texture and improves the tracks' homographies (median 0.27 ->
    # 0.12 px, measured)
    after = [error_px(capture, int(k), refined.homographies[int(k)]) for k in rescued]
    assert np.median(after) < 0.15 and np.median(after) < 0.6 * np.median(errors), after


def test_no_rescue_when_switched_off(sim_capture, monkeypatch):
    capture = open_capture(sim_capture)
    monkeypatch.setattr(guided, "best_candidate", lambda *args, **kwargs: None)
    monkeypatch.setattr(
        SiftMatcher,
        "run",
        lambda self, ctx, capture, selection: (_ for _ in ()).throw(
            StageError("no features", path=capture.yaml_path)
        ),
    )
    params = {**GuidedSiftMatcher.defaults(), "min_outline_agreement": None}
    ctx = StageContext("align", params)
    selection = Selection(indices=list(range(len(capture.frames))))
    with pytest.raises(StageError, match="none of the"):
        GuidedSiftMatcher().run(ctx, capture=capture, selection=selection)
