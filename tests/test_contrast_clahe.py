"""``contrast: clahe`` on the feature matchers: a faint texture beside a glint, which the global
stretch cannot lift (the glint sets its percentiles)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Selection
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import project_points
from difftex.plugins.align.features import find_features
from difftex.plugins.align.matcher import SiftMatcher
from difftex.stage import StageContext

W, H = 640, 480


def faint_texture_with_glint(seed: int = 0) -> np.ndarray:
    """Grey 0.45 with a texture of sd 0.012 (3 levels in 8 bits; at 0.015 auto aligns too, at
    0.008 neither does) and a glint that clips the middle."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.standard_normal((2 * H, 2 * W)).astype(np.float32), (0, 0), 2.0)
    texture = 0.45 + 0.012 * big / big.std()
    yy, xx = np.mgrid[0 : 2 * H, 0 : 2 * W]
    glint = 0.9 * np.exp(-(((xx - W) ** 2 + (yy - H) ** 2) / (2 * 180.0**2)))
    return np.clip(texture + glint, 0, 1).astype(np.float32)


@pytest.fixture(scope="module")
def glint_capture(tmp_path_factory):
    """The reference and a view of the same plane through a known homography (the glint stays
    where it is, as a highlight does when the view changes)."""
    scene = faint_texture_with_glint()
    root = tmp_path_factory.mktemp("glint")
    (root / "frames").mkdir()
    ref_from_scene = np.array([[1, 0, -W / 2], [0, 1, -H / 2], [0, 0, 1.0]])
    frame_from_scene = np.array([[0.97, 0.06, -W / 2 + 14], [-0.05, 1.02, -H / 2 - 9], [0, 0, 1]])
    frame_from_scene[2, :2] = [2e-5, -1e-5]
    for name, M in (("ref", ref_from_scene), ("view", frame_from_scene)):
        img = cv2.warpPerspective(scene, M, (W, H), flags=cv2.INTER_CUBIC)
        grey8 = np.round(img * 255).astype(np.uint8)
        cv2.imwrite(str(root / f"frames/{name}.png"), cv2.cvtColor(grey8, cv2.COLOR_GRAY2BGR))
    frames = [{"image": "frames/ref.png"}, {"image": "frames/view.png"}]
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": frames}, sort_keys=False)
    )
    truth = ref_from_scene @ np.linalg.inv(frame_from_scene)  # frame -> reference
    return open_capture(root), truth


def align(capture, contrast):
    params = SiftMatcher.defaults() | {"contrast": contrast}
    ctx = StageContext("align", params, seed=0)
    selection = Selection([0, 1])
    return SiftMatcher().run(ctx, capture=capture, selection=selection)["alignment"]


def test_clahe_finds_the_texture_the_stretch_cannot(glint_capture):
    capture, _ = glint_capture
    sift = cv2.SIFT_create()
    counts = {
        mode: len(find_features(sift, capture.load(0), 640, mode, None)[0])
        for mode in ("none", "stretch", "clahe")
    }
    assert counts["clahe"] > 5 * max(counts["none"], counts["stretch"], 20), counts


def test_clahe_aligns_where_auto_fails(glint_capture):
    """contrast auto (as is, then stretched) cannot align the view; clahe aligns it to within
    0.5 px of the true homography over the image."""
    capture, truth = glint_capture
    try:
        plain = align(capture, "auto")
        assert 1 in plain.dropped, plain.info.get(1)
    except StageError:
        pass
    aligned = align(capture, "clahe")
    assert aligned.aligned == [0, 1], aligned.dropped
    grid = np.stack(np.meshgrid(np.linspace(40, W - 40, 9), np.linspace(40, H - 40, 7)), -1)
    grid = grid.reshape(-1, 2)
    error = np.linalg.norm(
        project_points(aligned.homographies[1], grid) - project_points(truth, grid), axis=1
    )
    assert error.max() < 0.5, error.max()
