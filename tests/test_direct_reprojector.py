"""reprojector.direct: every frame resampled once into texture space, scored against the
simulator's truth (true homographies and corners: only the resampling differs)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from difftex import metrics
from difftex.artifacts import Alignment, Quad, Scores
from difftex.capture import open_capture
from difftex.plugins.composite.minimum import MinCompositor
from difftex.plugins.reproject.direct import DirectReprojector, band_crop
from difftex.plugins.reproject.warp import WarpReprojector, texture_to_reference
from difftex.stage import StageContext


def laplacian_variance(image: np.ndarray) -> float:
    grey = cv2.cvtColor(np.clip(image, 0, 1).astype(np.float32), cv2.COLOR_BGR2GRAY) * 255
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


@pytest.fixture(scope="module")
def oracle(sim_capture):
    """The capture with its true alignment and quad, and the truth texture (float BGR)."""
    root = sim_capture
    capture = open_capture(root)
    truth = yaml.safe_load((root / "ground_truth" / "truth.yaml").read_text())
    homs = {i: np.array(f["homography"], np.float64) for i, f in enumerate(truth["frames"])}
    n = len(capture.frames)
    tw, th = truth["texture_size_px"]
    inputs = {
        "capture": capture,
        "alignment": Alignment(homographies=homs),
        "scores": Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n))),
        "quad": Quad(corners=np.array(truth["material_corners"], np.float64), aspect=tw / th),
    }
    image = cv2.imread(str(root / "ground_truth" / truth["diffuse_texture"]), cv2.IMREAD_UNCHANGED)
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    return inputs, image.astype(np.float32) / scale, (tw, th)


def run_direct(inputs, **params):
    ctx = StageContext("reproject", DirectReprojector.defaults() | params, seed=0)
    return ctx, DirectReprojector().run(ctx, **inputs)


def two_step(inputs, size):
    ctx = StageContext("composite", MinCompositor.defaults(), seed=0)
    diffuse = MinCompositor().run(
        ctx, capture=inputs["capture"], alignment=inputs["alignment"], scores=inputs["scores"]
    )["diffuse"]
    params = WarpReprojector.defaults() | {"width": size[0], "height": size[1]}
    ctx = StageContext("reproject", params, seed=0)
    out = WarpReprojector().run(
        ctx, capture=inputs["capture"], diffuse=diffuse, quad=inputs["quad"]
    )
    return out["texture"].pixels


def test_sharp_direct_beats_compositing_then_warping(oracle):
    inputs, truth, size = oracle
    baseline = two_step(inputs, size)
    ctx, out = run_direct(inputs, width=size[0], height=size[1])
    texture = out["texture"].pixels
    assert texture.shape == (size[1], size[0], 3) and texture.dtype == np.float32
    mse_direct = metrics.texture_mse(texture, truth)
    mse_base = metrics.texture_mse(baseline, truth)
    sharp_direct = laplacian_variance(texture)
    sharp_base = laplacian_variance(baseline)
    sharp_truth = laplacian_variance(truth)
    print(
        f"texture mse: direct sharp {mse_direct:.3f}, min + warp {mse_base:.3f}; "
        f"laplacian variance: direct {sharp_direct:.1f}, min + warp {sharp_base:.1f}, "
        f"truth {sharp_truth:.1f}"
    )
    assert mse_direct < 0.95 * mse_base
    assert sharp_base < sharp_direct < sharp_truth * 1.1
    assert ctx.record["kernel"] == "sharp" and ctx.record["combine"] == "min"
    assert ctx.record["frames_used"] == list(range(len(inputs["capture"].frames)))
    assert ctx.record["texture_size"] == list(size)
    assert out["texture"].valid.all()
    assert out["texture"].info["aspect"] == pytest.approx(size[0] / size[1])


def test_bilinear_direct_matches_a_bilinear_min_in_texture_space(oracle):
    """kernel bilinear without prefilter: each texel is the minimum of the frames' bilinear
    samples at the texel's frame point, the definition itself."""
    inputs, _, size = oracle
    capture, homs = inputs["capture"], inputs["alignment"].homographies
    _, out = run_direct(
        inputs, width=size[0], height=size[1], kernel="bilinear", prefilter=False, memory_mb=16
    )
    T = texture_to_reference(inputs["quad"].corners, size)
    acc = np.full((size[1], size[0], 3), np.inf, np.float32)
    for i in range(len(capture.frames)):
        F = np.linalg.inv(T) @ homs[i]
        frame = capture.load(i)
        warped = cv2.warpPerspective(frame, F, size, flags=cv2.INTER_LINEAR)
        ones = cv2.warpPerspective(np.ones(frame.shape[:2], np.float32), F, size)
        np.minimum(acc, warped, out=acc, where=(ones >= 1 - 1e-4)[..., None])
    np.testing.assert_allclose(out["texture"].pixels, acc, atol=2e-6)


def test_bands_and_crops_do_not_change_the_result(oracle, monkeypatch):
    from difftex.plugins.reproject import direct

    inputs, _, size = oracle
    whole_ctx, whole = run_direct(inputs, width=size[0], height=size[1])
    assert whole_ctx.record["bands"] == 1
    # bands of 17 rows (a small memory budget on a big texture does the same)
    monkeypatch.setattr(direct, "band_rows", lambda *args: 17)
    ctx, banded = run_direct(inputs, width=size[0], height=size[1])
    assert ctx.record["bands"] == -(-size[1] // 17)
    np.testing.assert_allclose(banded["texture"].pixels, whole["texture"].pixels, atol=1e-5)


def test_band_crop_covers_the_band_footprint():
    F = np.array([[0.8, 0.05, -30.0], [-0.02, 0.75, -20.0], [1e-4, 2e-4, 1.0]])
    x0, y0, x1, y1 = band_crop(F, (480, 640), 300, 40, 80, margin=0)
    G = np.linalg.inv(F)
    ys, xs = np.mgrid[40:80, 0:300]
    p = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).T @ G.T
    qx, qy = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    assert qx.min() >= x0 - 1 and qx.max() <= x1 and qy.min() >= y0 - 1 and qy.max() <= y1
    assert band_crop(F, (480, 640), 300, 40, 80, margin=0) != (0, 0, 640, 480)
    far = np.array([[1.0, 0, 5000.0], [0, 1.0, 0], [0, 0, 1.0]])  # the band sees no pixel
    assert band_crop(far, (480, 640), 300, 0, 10, margin=4) is None


def test_texture_outside_every_frame_falls_back_to_the_reference(oracle):
    inputs, _, size = oracle
    capture = inputs["capture"]
    # a quad four times the image: the outer texels lie outside every frame
    w, h = capture.width, capture.height
    corners = np.array([[-1.5 * w, -1.5 * h], [2.5 * w, -1.5 * h], [2.5 * w, 2.5 * h]])
    corners = np.vstack([corners, [[-1.5 * w, 2.5 * h]]])
    ctx, out = run_direct(
        inputs | {"quad": Quad(corners=corners, aspect=w / h)}, width=160, height=120
    )
    texture = out["texture"]
    assert 0.05 < texture.valid.mean() < 0.9
    assert ctx.record["coverage_fraction"] == pytest.approx(texture.valid.mean(), abs=1e-5)
    assert any("outside" in warning for warning in ctx.warnings)
    # uncovered texels repeat the reference's border pixels: not black
    assert texture.pixels[~texture.valid].mean() > 0.05


def test_power_of_two_and_tileable(oracle):
    inputs, _, _ = oracle
    _, out = run_direct(inputs, width=100, height=75, power_of_two=True, tileable=True)
    assert out["texture"].pixels.shape[:2] == (64, 128)
    tiled = out["tileable"].pixels
    np.testing.assert_allclose(tiled[:, 0], tiled[:, -1], atol=1e-6)


def test_agree_combines_several_frames_per_texel(oracle):
    inputs, truth, size = oracle
    ctx, out = run_direct(inputs, width=size[0], height=size[1], combine="agree")
    texture = out["texture"].pixels
    mse_agree = metrics.texture_mse(texture, truth)
    _, plain = run_direct(inputs, width=size[0], height=size[1])
    mse_min = metrics.texture_mse(plain["texture"].pixels, truth)
    print(f"texture mse: agree {mse_agree:.3f}, min {mse_min:.3f}")
    assert ctx.record["combine"] == "agree"
    assert ctx.record["support_mean"] > 2.0  # a mean of several frames, not one minimum
    assert ctx.record["noise"]["source"] in ("sensor", "data", "sensor+data")
    assert mse_agree < 1.5 * mse_min
    assert out["texture"].valid.all()
