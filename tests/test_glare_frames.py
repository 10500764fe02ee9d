"""Issue 17, item 4: frames that see past the glare are kept, and no seam shows where they end.

The glossy book (tests/glare_book.py): three JPEG photos without IMU, the reference with a
saturating flash glare, a side view covering about 65 % of the cover that sees the glare spot
without glare. Before: the scorer refused both other frames (NCC 0.50 and 0.47) and the texture
kept the whole glare.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.plugins.composite.minimum import MinCompositor, feather_weights
from difftex.plugins.composite.minimum_opencl import MinOpenclCompositor
from difftex.plugins.score.ncc import NccScorer
from difftex.stage import StageContext

sys.path.insert(0, str(Path(__file__).parent))
import glare_book  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def book(tmp_path_factory):
    return glare_book.write_book_capture(tmp_path_factory.mktemp("book"))


def score(capture, homographies, **params):
    ctx = StageContext(stage_id="score", params=NccScorer.defaults() | params, seed=0)
    alignment = Alignment(homographies=dict(enumerate(homographies)))
    return NccScorer().run(ctx, capture=capture, alignment=alignment)["scores"], ctx


def test_glare_masked_ncc_keeps_the_side_view_and_refuses_misalignment(book):
    capture = open_capture(book)
    truth = glare_book.homographies()
    scores, ctx = score(capture, truth)
    assert scores.kept == [0, 1, 2]
    assert scores.ncc[1] > 0.95 and scores.ncc[2] > 0.95, scores.ncc
    assert 0.2 < ctx.record["glare_masked"]["2"] < 0.6  # the glare, not the whole overlap
    # unmasked, glare dominates the grey variance: both frames would be refused
    with pytest.raises(Exception, match="all 2 aligned frames were rejected"):
        score(capture, truth, glare_mask=False)
    # misaligned by 8 px across the printed bars: still refused with the mask (0.43; along
    # them the coarse print still correlates: 0.75, borderline)
    shift = np.array([[1, 0, 0], [0, 1, 8.0], [0, 0, 1]])
    scores, _ = score(capture, [truth[0], truth[1], shift @ truth[2]])
    assert scores.ncc[2] < 0.75 and 2 not in scores.kept
    # mapped (almost) off the reference: dropped for overlap, whatever the mask
    far = np.array([[1, 0, 300.0], [0, 1, 0], [0, 0, 1]]) @ truth[2]
    scores, _ = score(capture, [truth[0], truth[1], far])
    assert scores.dropped[2].startswith("overlap 0.0")


@pytest.mark.parametrize("pipeline", ["default", "best"])
@pytest.mark.slow
def test_three_book_photos_lose_their_glare(book, tmp_path, pipeline):
    out = tmp_path / pipeline
    subprocess.run(
        [
            "difftex",
            "-q",
            "run",
            str(ROOT / "pipelines" / f"{pipeline}.yaml"),
            "--capture",
            str(book),
            "--out",
            str(out),
            "--no-cache",
            "--no-debug",
        ],
        check=True,
    )
    report = json.loads((out / "report.json").read_text())
    kept = [s for s in report["stages"] if s["id"] == "score"][0]["record"]["kept"]
    assert kept == [0, 1, 2]
    diffuse = cv2.imread(str(out / "diffuse.png")).astype(np.float32) / 255
    left = glare_book.glare_left(diffuse)
    assert abs(left) < 0.3, left  # the check of issue 17: under 0.3x the reference's glare
    reference_only = glare_book.glare_left(glare_book.render_frames()[0])
    assert reference_only == pytest.approx(1.0)


# --------------------------------------------------------------------------- seams

W, H = 240, 160
EDGE = 120  # the partial frame covers reference columns >= EDGE


def seam_capture(root: Path) -> Path:
    """Reference: smooth texture plus a broad glare centred right of EDGE; frame 1: the right
    half of the view, 10 % under-exposed (linear), no glare."""
    rng = np.random.default_rng(5)
    wide = cv2.GaussianBlur(rng.random((H, W + EDGE)).astype(np.float32), (0, 0), 3.0)
    wide = 0.3 + (wide - wide.mean()) * (0.05 / wide.std())
    albedo = glare_book.to_linear(np.repeat(wide[..., None], 3, axis=2))
    ys, xs = np.mgrid[0:H, 0:W]
    lit = (
        albedo[:, :W]
        + 0.25 * np.exp(-((xs - 135) ** 2 + (ys - 80) ** 2) / (2 * 25.0**2))[..., None]
    )
    frames = [lit, 0.9 * albedo[:, EDGE : EDGE + W]]
    (root / "frames").mkdir(parents=True, exist_ok=True)
    entries = []
    for k, img in enumerate(frames):
        name = f"frames/{k}.png"
        encoded = glare_book.to_srgb(img) * 65535
        cv2.imwrite(str(root / name), np.clip(np.rint(encoded), 0, 65535).astype(np.uint16))
        entries.append({"image": name})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": entries})
    )
    return root


def composite(stage, capture, **params):
    ctx = StageContext("composite", stage.defaults() | params, seed=0)
    alignment = Alignment(
        homographies={0: np.eye(3), 1: np.array([[1, 0, float(EDGE)], [0, 1, 0], [0, 0, 1]])}
    )
    out = stage.run(
        ctx, capture=capture, alignment=alignment, scores=Scores(ncc={1: 0.9}, kept=[0, 1])
    )["diffuse"]
    return out.pixels, ctx.record


def seam_ratio(image: np.ndarray) -> float:
    """Mean |horizontal step| across the coverage edge over the mean of the interior's."""
    step = np.abs(np.diff(image.mean(axis=2), axis=1))
    return float(step[:, EDGE - 1].mean() / step[:, 20 : EDGE - 20].mean())


@pytest.fixture(scope="module")
def seam(tmp_path_factory):
    return open_capture(seam_capture(tmp_path_factory.mktemp("seam")))


def test_exposure_and_feathering_hide_the_seam(seam):
    hard, _ = composite(MinCompositor(), seam)
    soft, record = composite(MinCompositor(), seam, exposure=True, feather_px=24)
    assert seam_ratio(hard) > 4.0
    assert seam_ratio(soft) < 1.5
    assert record["gains_bgr"]["1"] == pytest.approx([0.9] * 3, abs=0.01)
    # past the band the minimum is the frame's, exposure-matched: the glare is gone there
    inner = soft[:, EDGE + 30 :]
    truth = glare_book.to_srgb(glare_book.to_linear(seam.load(1))[:, 30:] / 0.9)
    assert np.abs(inner - truth[:, : inner.shape[1]]).max() < 0.01


def test_feather_weights_ramp_from_the_coverage_edge():
    valid = np.zeros((10, 40), bool)
    valid[:, 10:] = True
    w = feather_weights(valid, 8)
    assert w[5, 9] == 0 and w[5, 10] == pytest.approx(1 / 8) and w[5, 25] == 1.0
    assert w[5, 39] == 1.0  # the image border is no coverage edge


def test_opencl_twin_matches_with_exposure_and_feathering(ocl, seam):
    params = {"exposure": True, "feather_px": 24}
    reference, _ = composite(MinCompositor(), seam, **params)
    fused, record = composite(MinOpenclCompositor(), seam, **params)
    assert np.abs(fused - reference).max() < 1e-6
    assert record["gains_bgr"]["1"] == pytest.approx([0.9] * 3, abs=0.01)
    plain, _ = composite(MinOpenclCompositor(), seam)
    assert np.abs(plain - composite(MinCompositor(), seam)[0]).max() < 1 / 255
