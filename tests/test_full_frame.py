"""Surfaces that fill the frame (issue 17): ``segmenter.full_frame``, ``fitter.largest_rectangle``,
``pipelines/wall.yaml``, and the flood fill's refusal of a mask cut out of such a surface.

Synthetic masks with known answers, the rectangle search against a brute force, a simulated
capture cropped so that the sample fills every frame, and the Oxford 'wall' photographs (read
from ../shared/data when present, skipped otherwise; research licence, never copied here).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import difftex
from difftex.artifacts import Image, Mask
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.plugins.fit.largest_rectangle import (
    LargestRectangleFitter,
    largest_rectangle,
    rectangle_corners,
)
from difftex.plugins.segment.floodfill import FILL_ADVICE, FloodfillSegmenter, outline_border_share
from difftex.plugins.segment.full_frame import FullFrameSegmenter, full_frame_mask
from difftex.stage import StageContext

ROOT = Path(__file__).resolve().parents[1]
WALL_PIPELINE = ROOT / "pipelines" / "wall.yaml"
WALL = ROOT.parent / "shared" / "data" / "oxford" / "wall"
WALL_SIZE = (880, 680)  # img1 is 1000x700, the others 880x680: img1 cropped at its top-left
#: the refusal's advice as the API words it too (it rewrites --corners as corners=...)
ADVICE = "the sample seems to fill the frame: use pipelines/wall.yaml (segmenter.full_frame)"


def read_image(path) -> np.ndarray:
    """An 8-bit picture as float32 BGR in [0, 1] (the artifacts' scale)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.dtype == np.uint8, path
    return img.astype(np.float32) / 255.0


def brute_force(mask) -> int:
    """The largest all-True axis-aligned rectangle's area, by trying every rectangle."""
    h, w = mask.shape
    table = np.zeros((h + 1, w + 1), dtype=int)
    table[1:, 1:] = mask.cumsum(0).cumsum(1)
    best = 0
    for y0 in range(h):
        for y1 in range(y0 + 1, h + 1):
            for x0 in range(w):
                for x1 in range(x0 + 1, w + 1):
                    area = (y1 - y0) * (x1 - x0)
                    filled = table[y1, x1] - table[y0, x1] - table[y1, x0] + table[y0, x0]
                    if filled == area and area > best:
                        best = area
    return best


# ---------------------------------------------------------------------------- largest rectangle


def test_largest_rectangle_of_known_masks():
    full = np.ones((6, 9), bool)
    assert largest_rectangle(full) == (0, 0, 9, 6)
    assert largest_rectangle(np.zeros((4, 4), bool)) is None
    holed = full.copy()
    holed[2, 3] = False  # best: rows 3..5 x 9 columns (27) over rows 0..1 (18), columns 4..8 (30)
    assert largest_rectangle(holed) == (4, 0, 9, 6)
    ell = np.zeros((10, 10), bool)
    ell[:, :3] = True  # 30
    ell[6:, :] = True  # 40, the winner
    assert largest_rectangle(ell) == (0, 6, 10, 10)
    one = np.zeros((5, 7), bool)
    one[3, 4] = True
    assert largest_rectangle(one) == (4, 3, 5, 4)


def test_largest_rectangle_matches_a_brute_force_on_random_masks():
    rng = np.random.default_rng(17)
    for trial in range(150):
        h, w = rng.integers(1, 9, size=2)
        mask = rng.random((h, w)) < rng.uniform(0.3, 0.95)
        rect = largest_rectangle(mask)
        want = brute_force(mask)
        if want == 0:
            assert rect is None
            continue
        x0, y0, x1, y1 = rect
        assert (x1 - x0) * (y1 - y0) == want, (trial, mask.astype(int), rect)
        assert mask[y0:y1, x0:x1].all()


def test_rectangle_corners_are_the_pixels_outer_edges():
    np.testing.assert_array_equal(
        rectangle_corners((0, 0, 640, 480)),
        [[-0.5, -0.5], [639.5, -0.5], [639.5, 479.5], [-0.5, 479.5]],
    )
    np.testing.assert_array_equal(
        rectangle_corners((2, 3, 5, 9)), [[1.5, 2.5], [4.5, 2.5], [4.5, 8.5], [1.5, 8.5]]
    )


# ---------------------------------------------------------------------------- the stages


def test_full_frame_mask_and_margin():
    assert full_frame_mask(None, (20, 30)).all()
    m = full_frame_mask(None, (20, 30), margin=3)
    assert m.sum() == (20 - 6) * (30 - 6) and m[3:17, 3:27].all()
    valid = np.zeros((20, 30), bool)
    valid[5:, 10:] = True
    m = full_frame_mask(valid, (20, 30), margin=2)
    want = np.zeros_like(valid)
    want[7:18, 12:28] = True
    np.testing.assert_array_equal(m, want)


@pytest.fixture(scope="module")
def studio(sim_capture):
    return open_capture(sim_capture)


def test_stages_on_a_partial_composite_give_the_largest_covered_rectangle(studio):
    """A composite covering only the lower right of the frame: the quad is that part's largest
    rectangle (here the covered block itself, less the margin), aspect its pixel ratio."""
    w, h = studio.width, studio.height
    valid = np.zeros((h, w), bool)
    valid[40:, 100:] = True
    valid[40:60, 100:120] = False  # a notch: the best rectangle leaves it out
    diffuse = Image(pixels=np.full((h, w, 3), 0.5, np.float32), valid=valid)
    ctx = StageContext("segment", FullFrameSegmenter.defaults() | {"margin": 2})
    mask = FullFrameSegmenter().run(ctx, studio, diffuse)["mask"]
    assert ctx.record["coverage_fraction"] == pytest.approx(valid.mean())
    fit_ctx = StageContext("fit", LargestRectangleFitter.defaults())
    quad = LargestRectangleFitter().run(fit_ctx, studio, diffuse, mask)["quad"]
    # covered x 100..319, y 40..239; less 2 px: x 102..317, y 42..237; the notch (to y 61,
    # x 121 after the margin) cuts either rows (y 62..237: 216 x 176) or columns (x 122..317:
    # 196 x 196 = 38416 > 38016)
    np.testing.assert_allclose(
        quad.corners, [[121.5, 41.5], [317.5, 41.5], [317.5, 237.5], [121.5, 237.5]]
    )
    assert quad.aspect == pytest.approx(1.0)
    assert fit_ctx.record["full_frame"] is False


def test_fitter_refuses_a_tiny_rectangle(studio):
    w, h = studio.width, studio.height
    m = np.zeros((h, w), bool)
    m[10:20, 10:20] = True
    diffuse = Image(pixels=np.zeros((h, w, 3), np.float32))
    with pytest.raises(StageError, match="min_area_fraction"):
        LargestRectangleFitter().run(
            StageContext("fit", LargestRectangleFitter.defaults()), studio, diffuse, Mask(mask=m)
        )


# ---------------------------------------------------------------------------- flood-fill refusal


def test_outline_border_share():
    assert outline_border_share(np.ones((30, 40), bool)) == 1.0
    inside = np.zeros((30, 40), bool)
    inside[5:25, 5:35] = True
    assert outline_border_share(inside) == 0.0
    cut = np.zeros((30, 40), bool)
    cut[:, :20] = True  # three sides on the border (30 + 19 + 19 = 68 px), one inside (28)
    assert outline_border_share(cut) == pytest.approx(68 / 96)


def textured_frame(h, w, spots: bool) -> np.ndarray:
    """A frame of brick-like texture, with no table anywhere; ``spots``: two patches of paint
    (2 % of the frame), which the flood fill alone would return as the sample (graf's blob)."""
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    grey = 0.35 + 1.5 * (noise - noise.mean())
    pixels = np.dstack([grey * 0.8, grey * 0.9, grey * 1.1])
    if spots:
        pixels[100:120, 60:90] = (0.1, 0.6, 0.2)
        pixels[150:160, 200:250] = (0.1, 0.6, 0.2)
    return np.clip(pixels, 0, 1).astype(np.float32)


@pytest.mark.parametrize("spots", [True, False], ids=["paint-spots", "uniform"])
def test_floodfill_refuses_a_textured_frame_with_advice(studio, spots):
    """The advice (wall.yaml or --corners), not a blob of 2 % and not 'lower tolerance' alone."""
    pixels = textured_frame(studio.height, studio.width, spots)
    with pytest.raises(StageError) as info:
        FloodfillSegmenter().run(
            StageContext("segment", FloodfillSegmenter.defaults()), studio, Image(pixels=pixels)
        )
    assert FILL_ADVICE in str(info.value)
    if spots:
        assert "border is textured" in str(info.value)
        # fill_check off: the blob comes back, as before the check
        params = FloodfillSegmenter.defaults() | {"fill_check": False, "min_area_fraction": 0.0}
        mask = (
            FloodfillSegmenter()
            .run(StageContext("segment", params), studio, Image(pixels=pixels))["mask"]
            .mask
        )
        assert 0.005 < mask.mean() < 0.03


def test_floodfill_keeps_a_sample_on_a_plain_table(studio):
    """The usual case is untouched: the simulator's diffuse truth segments with no refusal."""
    truth = read_image(Path(studio.root) / "ground_truth" / "diffuse_reference.png")
    ctx = StageContext("segment", FloodfillSegmenter.defaults())
    mask = FloodfillSegmenter().run(ctx, studio, Image(pixels=truth))["mask"]
    assert 0.3 < mask.mask.mean() < 0.45
    assert ctx.record["outline_border_fraction"] == 0.0


# ---------------------------------------------------------------------------- wall.yaml


def crop_capture(src: Path, dst: Path, box) -> Path:
    """``src`` with every frame cut to the same pixel ``box`` (x0, y0, x1, y1), intrinsics
    shifted to match, orientations kept, without ground truth."""
    x0, y0, x1, y1 = box
    data = yaml.safe_load((src / "capture.yaml").read_text())
    (dst / "frames").mkdir(parents=True)
    for frame in data["frames"]:
        img = cv2.imread(str(src / frame["image"]), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / frame["image"]), img[y0:y1, x0:x1])
    cam = data["camera"]
    data["camera"] = cam | {
        "width": x1 - x0,
        "height": y1 - y0,
        "cx": cam["cx"] - x0,
        "cy": cam["cy"] - y0,
    }
    data.pop("metadata", None)
    (dst / "capture.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return dst


@pytest.fixture(scope="module")
def filled(sim_capture, tmp_path_factory):
    """The studio capture cut to a box inside the sample's reference outline (corners about
    (63, 48) ... (255, 192) at 320x240): the sample fills the reference frame."""
    box = (72, 56, 248, 184)
    cap = crop_capture(Path(sim_capture), tmp_path_factory.mktemp("filled") / "capture", box)
    truth = read_image(Path(sim_capture) / "ground_truth" / "diffuse_reference.png")
    return cap, truth[box[1] : box[3], box[0] : box[2]]


def test_wall_pipeline_on_a_sample_that_fills_the_frame(filled, tmp_path):
    cap, truth = filled
    report = difftex.run(WALL_PIPELINE, capture=cap, out=tmp_path / "run", use_cache=False)
    assert report["texture_size"] == [176, 128]
    np.testing.assert_allclose(
        report["corners"], [[-0.5, -0.5], [175.5, -0.5], [175.5, 127.5], [-0.5, 127.5]]
    )
    texture = read_image(tmp_path / "run" / "texture.png")
    reference = read_image(
        cap / yaml.safe_load((cap / "capture.yaml").read_text())["frames"][0]["image"]
    )
    mse = float(np.mean((texture * 255 - truth * 255) ** 2))
    mse_reference = float(np.mean((reference * 255 - truth * 255) ** 2))
    # the texture is the composite pixel for pixel, highlights removed: measured 7.0 against
    # the reference frame's 142 (studio, 320x240, 13 frames)
    assert mse < 15 and mse * 3 < mse_reference, (mse, mse_reference)


def test_default_pipeline_refuses_the_filled_frame_with_advice(filled, tmp_path):
    cap, _ = filled
    with pytest.raises(StageError) as info:
        difftex.run(
            ROOT / "pipelines" / "numpy.yaml", capture=cap, out=tmp_path / "run", use_cache=False
        )
    assert ADVICE in str(info.value)


# ---------------------------------------------------------------------------- Oxford wall


@pytest.fixture(scope="module")
def oxford_wall(tmp_path_factory):
    if not all((WALL / f"img{k}.ppm").exists() for k in range(1, 7)):
        pytest.skip("Oxford wall data not present (../shared/data/oxford/wall)")
    root = tmp_path_factory.mktemp("oxford-wall")
    (root / "frames").mkdir()
    frames = []
    for k in range(1, 7):
        img = cv2.imread(str(WALL / f"img{k}.ppm"))[: WALL_SIZE[1], : WALL_SIZE[0]]
        cv2.imwrite(str(root / f"frames/img{k}.png"), img)
        frames.append({"image": f"frames/img{k}.png"})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": frames}, sort_keys=False)
    )
    return root


def test_oxford_wall_texture_covers_the_frame(oxford_wall, tmp_path):
    report = difftex.run(WALL_PIPELINE, capture=oxford_wall, out=tmp_path / "run", use_cache=False)
    corners = np.asarray(report["corners"], dtype=np.float32)
    coverage = cv2.contourArea(corners) / (WALL_SIZE[0] * WALL_SIZE[1])
    assert coverage >= 0.9, coverage  # measured 1.0: every pixel covered, the whole frame
    w, h = report["texture_size"]
    assert w * h >= 0.9 * WALL_SIZE[0] * WALL_SIZE[1]
    assert len(report["frames"]["used"]) >= 2
    # an identity warp: the texture is the diffuse image
    texture = read_image(tmp_path / "run" / "texture.png")
    diffuse = read_image(tmp_path / "run" / "diffuse.png")
    assert np.abs(texture - diffuse).max() <= 1.5 / 255


def test_oxford_wall_default_pipeline_refuses_with_advice(oxford_wall, tmp_path):
    with pytest.raises(StageError) as info:
        difftex.run(
            ROOT / "pipelines" / "numpy.yaml",
            capture=oxford_wall,
            out=tmp_path / "r",
            use_cache=False,
        )
    assert ADVICE in str(info.value)
