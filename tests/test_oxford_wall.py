"""Real photographs: the default SIFT matcher on the Oxford 'wall' sequence.

img1 is the reference; ``H1toKp`` maps img1 pixels to imgK pixels, so the truth for our
frame -> reference homography is ``inv(H1toK)``. img1 (1000x700) is cropped at its top-left to
the 880x680 of the other images: a top-left crop keeps pixel coordinates, and a capture needs
frames of one size.

The published homographies are not exact for these files: warping imgK by them correlates
worse with img1 (NCC 0.78 for img2) than warping by our estimate (0.94), and they disagree with
it by up to 3-4 px at the far corners of img1. So the test asks for agreement on average over the
part of img1 that imgK sees (a grid), a bound on the worst grid point, and that our estimate
aligns the pixels at least as well as the published one.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Selection
from difftex.capture import open_capture
from difftex.geometry import project_points, warp_to_reference
from difftex.plugins.align.ecc import EccRefiner
from difftex.plugins.align.guided import GuidedSiftMatcher
from difftex.plugins.align.matcher import SiftMatcher
from difftex.plugins.score.ncc import masked_ncc
from difftex.stage import StageContext

WALL = Path(__file__).resolve().parents[2] / "shared" / "data" / "oxford" / "wall"
SIZE = (880, 680)
PAIRS = (2, 3, 4)

pytestmark = pytest.mark.skipif(
    not (WALL / "img1.ppm").exists() or not all((WALL / f"H1to{k}p").exists() for k in PAIRS),
    reason="Oxford wall data not present",
)


@pytest.fixture(scope="module")
def wall(tmp_path_factory):
    root = tmp_path_factory.mktemp("wall")
    (root / "frames").mkdir()
    frames = []
    for k in (1, *PAIRS):
        img = cv2.imread(str(WALL / f"img{k}.ppm"))
        img = img[: SIZE[1], : SIZE[0]]
        assert img.shape[:2] == (SIZE[1], SIZE[0])
        cv2.imwrite(str(root / f"frames/img{k}.png"), img)
        frames.append({"image": f"frames/img{k}.png"})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": frames}, sort_keys=False)
    )
    capture = open_capture(root)
    ctx = StageContext(stage_id="align", params=SiftMatcher.defaults(), seed=0)
    alignment = SiftMatcher().run(
        ctx, capture=capture, selection=Selection(list(range(len(frames))))
    )["alignment"]
    truths = {i: np.loadtxt(WALL / f"H1to{k}p") for i, k in enumerate(PAIRS, start=1)}
    return capture, alignment, truths


def grid_errors(H_est, H_1toK):
    """Distances, in img1 pixels, between grid points p of img1 that imgK sees and
    H_est(H_1toK(p)) (the round trip img1 -> imgK by the truth -> img1 by the estimate)."""
    xs, ys = np.meshgrid(np.linspace(0, SIZE[0] - 1, 23), np.linspace(0, SIZE[1] - 1, 18))
    grid = np.column_stack([xs.ravel(), ys.ravel()])
    seen = project_points(H_1toK, grid)
    inside = ((seen >= 0) & (seen <= np.array(SIZE) - 1)).all(axis=1)
    return np.linalg.norm(project_points(H_est, seen[inside]) - grid[inside], axis=1)


@pytest.mark.parametrize("frame", [1, 2, 3], ids=[f"1-{k}" for k in PAIRS])
def test_sift_agrees_with_the_published_homography(wall, frame):
    capture, alignment, truths = wall
    assert frame not in alignment.dropped, alignment.dropped
    errors = grid_errors(alignment.homographies[frame], truths[frame])
    assert len(errors) > 300
    assert errors.mean() < 3.0, f"mean {errors.mean():.2f} px"
    assert errors.max() < 6.0, f"max {errors.max():.2f} px"
    assert alignment.info[frame]["n_inliers"] > 500


@pytest.mark.parametrize("frame", [1, 2, 3], ids=[f"1-{k}" for k in PAIRS])
def test_estimate_aligns_pixels_at_least_as_well_as_the_published_one(wall, frame):
    capture, alignment, truths = wall
    ref = cv2.cvtColor(capture.load(0), cv2.COLOR_BGR2GRAY)
    img = cv2.cvtColor(capture.load(frame), cv2.COLOR_BGR2GRAY)
    warped, valid = warp_to_reference(img, alignment.homographies[frame], SIZE)
    ours = masked_ncc(warped, ref, valid)
    warped, valid = warp_to_reference(img, np.linalg.inv(truths[frame]), SIZE)
    published = masked_ncc(warped, ref, valid)
    assert ours >= published
    assert ours > 0.8


@pytest.fixture(scope="module")
def best(wall):
    """best.yaml's alignment on the same frames: matcher.guided (no orientations here: plain
    SIFT) then aligner.refine_ecc, both with their defaults."""
    capture = wall[0]
    ctx = StageContext(stage_id="align", params=GuidedSiftMatcher.defaults(), seed=0)
    aligned = GuidedSiftMatcher().run(
        ctx, capture=capture, selection=Selection(list(range(len(capture.frames))))
    )["alignment"]
    ctx = StageContext(stage_id="refine", params=EccRefiner.defaults(), seed=0)
    return EccRefiner().run(ctx, capture=capture, alignment=aligned)["alignment"]


@pytest.mark.parametrize("frame", [1, 2, 3], ids=[f"1-{k}" for k in PAIRS])
def test_refinement_is_no_worse_than_the_features(wall, best, frame):
    """The refined homographies of best.yaml are no farther from the published truth than the
    default matcher's by more than 0.2 px on average over the grid (measured: 1-2 1.46 -> 1.44,
    1-3 0.69 -> 0.75, 1-4 1.40 -> 1.32; the truth itself is off by a few px at the far
    corners), and no frame is dropped. The refinement was accepted (it raised the agreement,
    kept the inliers) and carries the figures it was judged by."""
    capture, alignment, truths = wall
    assert frame in best.aligned, best.dropped
    default = grid_errors(alignment.homographies[frame], truths[frame]).mean()
    refined = grid_errors(best.homographies[frame], truths[frame]).mean()
    assert refined <= default + 0.2, (default, refined)
    info = best.info[frame]
    assert info["refine_status"] == "accepted"
    assert info["agreement_refined"] >= info["agreement_unrefined"]
    assert info["feature_error_px_refined"] < 1.0
    assert len(best.inliers[frame]) >= 500


OBLIQUE = (5, 6)


@pytest.fixture(scope="module")
def oblique(tmp_path_factory):
    """img1 with the two most oblique views (5, 6), aligned by plain SIFT and with the affine
    fallback made to try both (``affine_below`` 1000: plain SIFT keeps 177-192 inliers on
    them, more than the default's 50)."""
    if not all((WALL / f"H1to{k}p").exists() for k in OBLIQUE):
        pytest.skip("Oxford wall views 5 and 6 not present")
    root = tmp_path_factory.mktemp("wall-oblique")
    (root / "frames").mkdir()
    frames = []
    for k in (1, *OBLIQUE):
        cv2.imwrite(
            str(root / f"frames/img{k}.png"), cv2.imread(str(WALL / f"img{k}.ppm"))[:680, :880]
        )
        frames.append({"image": f"frames/img{k}.png"})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": frames}, sort_keys=False)
    )
    capture = open_capture(root)
    selection = Selection(list(range(len(frames))))
    out = {}
    for mode, extra in (("off", {}), ("fallback", {"affine": "fallback", "affine_below": 1000})):
        ctx = StageContext(stage_id="align", params=SiftMatcher.defaults() | extra, seed=0)
        out[mode] = SiftMatcher().run(ctx, capture=capture, selection=selection)["alignment"]
    truths = {i: np.loadtxt(WALL / f"H1to{k}p") for i, k in enumerate(OBLIQUE, start=1)}
    return capture, out, truths


@pytest.mark.parametrize("frame", [1, 2], ids=[f"1-{k}" for k in OBLIQUE])
def test_oblique_views_with_affine_fallback(oblique, frame):
    """Plain SIFT already aligns the wall's most oblique views (grid mean / max against the
    published homography: 1-5 1.45 / 6.40 px, 1-6 2.57 / 7.77 px, 192 and 177 inliers); the
    affine features find more matches on 1-5 (590 inliers, kept: 1.48 / 6.58 px) and fewer
    on 1-6 (163: the plain fit is kept). The published homographies are the limit here: they
    align the pixels worse than either estimate (NCC 0.66 and 0.63 against 0.81 and 0.74)."""
    capture, out, truths = oblique
    ref = cv2.cvtColor(capture.load(0), cv2.COLOR_BGR2GRAY)
    img = cv2.cvtColor(capture.load(frame), cv2.COLOR_BGR2GRAY)
    warped, valid = warp_to_reference(img, np.linalg.inv(truths[frame]), SIZE)
    published = masked_ncc(warped, ref, valid)
    plain, affine = out["off"], out["fallback"]
    assert "affine_reason" not in plain.info[frame]
    info = affine.info[frame]
    assert info["affine_reason"].startswith("plain fit has fewer than")
    assert info["affine_inliers"] >= 100
    for alignment in (plain, affine):
        assert frame in alignment.aligned, alignment.dropped
        errors = grid_errors(alignment.homographies[frame], truths[frame])
        assert errors.mean() < 3.0 and errors.max() < 8.5, (errors.mean(), errors.max())
        warped, valid = warp_to_reference(img, alignment.homographies[frame], SIZE)
        assert masked_ncc(warped, ref, valid) > published + 0.05
    chosen = affine.homographies[frame]
    assert grid_errors(chosen, truths[frame]).mean() < (
        grid_errors(plain.homographies[frame], truths[frame]).mean() + 0.2
    )
