"""reprojector.warp: corner convention, perspective-correct reproduction, aspect, anti-aliasing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import write_capture

from difftex.artifacts import Image, Quad
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.plugins.reproject.warp import (
    WarpReprojector,
    default_size,
    minification,
    reproject,
    supersample_factor,
    texture_size,
    texture_to_reference,
)
from difftex.stage import StageContext

TILTED = np.array([[40.3, 30.2], [260.7, 45.1], [250.2, 210.6], [30.9, 190.4]])


def smooth_texture(w=160, h=120, seed=0):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.5)
    return np.clip(0.5 + (tex - 0.5) * 3, 0, 1).astype(np.float32)


def levels_mse(a, b, border=2):
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[border:-border, border:-border]
    return float(np.mean((d * 255) ** 2))


def run_stage(tmp_path, image, corners, aspect, **params):
    capture = open_capture(
        write_capture(tmp_path / "cap", n_frames=1, size=(image.shape[1], image.shape[0]))
    )
    ctx = StageContext("reproject", WarpReprojector.defaults() | params, seed=0)
    out = WarpReprojector().run(
        ctx,
        capture=capture,
        diffuse=Image(image),
        quad=Quad(np.asarray(corners, np.float64), aspect),
    )
    return out["texture"], ctx


def test_identity_corners_give_the_image_back():
    img = smooth_texture(64, 48)
    corners = [[-0.5, -0.5], [63.5, -0.5], [63.5, 47.5], [-0.5, 47.5]]
    for interp in ("linear", "cubic"):
        np.testing.assert_allclose(reproject(img, corners, (64, 48), interp), img, atol=1e-5)


def test_shifted_corners_crop_at_the_pixel_edges():
    img = smooth_texture(64, 48)
    corners = np.array([[-0.5, -0.5], [19.5, -0.5], [19.5, 14.5], [-0.5, 14.5]]) + [10, 5]
    np.testing.assert_allclose(reproject(img, corners, (20, 15)), img[5:20, 10:30], atol=1e-5)


def test_texture_to_reference_maps_pixel_edges_to_corners():
    T = texture_to_reference(TILTED, (160, 120))
    src = np.array([[-0.5, -0.5, 1], [159.5, -0.5, 1], [159.5, 119.5, 1], [-0.5, 119.5, 1]])
    hom = src @ T.T
    np.testing.assert_allclose(hom[:, :2] / hom[:, 2:], TILTED, atol=1e-9)


def test_reproduces_a_perspective_warped_texture(tmp_path):
    tex = smooth_texture()
    T = texture_to_reference(TILTED, (160, 120))
    ref = cv2.warpPerspective(
        tex, T, (300, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
    )
    texture, ctx = run_stage(tmp_path, ref, TILTED, 160 / 120, width=160)
    assert texture.pixels.shape == (120, 160, 3)
    assert levels_mse(texture.pixels, tex) < 1.0
    # a quad off by one pixel at one corner is measurably worse: the test sees geometry
    wrong = TILTED + [[1.0, 0], [0, 0], [0, 0], [0, 0]]
    assert levels_mse(reproject(ref, wrong, (160, 120)), tex) > 3.0
    assert ctx.record["texture_size"] == [160, 120]
    assert texture.valid.all()


def test_bilinear_blurs_more_than_the_default_cubic():
    tex = smooth_texture()
    corners = np.array([[10.3, 10.3], [190.3, 19.3], [183.9, 145.3], [17.5, 139.9]])
    T = texture_to_reference(corners, (160, 120))
    ref = cv2.warpPerspective(
        tex, T, (210, 160), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
    )
    cubic = levels_mse(reproject(ref, corners, (160, 120), "cubic"), tex)
    linear = levels_mse(reproject(ref, corners, (160, 120), "linear"), tex)
    assert cubic < 1.0 < linear


def test_size_follows_the_metric_aspect():
    # a 2:1 rectangle seen in perspective: the image quad's own proportions are not 2:1
    corners = np.array([[50.0, 40.0], [250.0, 60.0], [240.0, 130.0], [60.0, 140.0]])
    w, h = default_size(corners, 2.0)
    top, bottom = np.linalg.norm(corners[1] - corners[0]), np.linalg.norm(corners[2] - corners[3])
    assert w == round(max(top, bottom)) and h == round(w / 2.0)
    assert texture_size(corners, 2.0, width=100) == (100, 50)
    assert texture_size(corners, 2.0, height=30) == (60, 30)
    assert texture_size(corners, 2.0, 70, 20) == (70, 20)


def test_stage_default_size_and_aspect(tmp_path):
    img = smooth_texture(320, 240)
    texture, ctx = run_stage(tmp_path, img, TILTED, 1.5)
    h, w = texture.pixels.shape[:2]
    assert (w, h) == default_size(TILTED, 1.5)
    assert abs(w / h - 1.5) < 0.01


def test_minified_fine_checker_is_uniform_grey():
    yy, xx = np.mgrid[0:480, 0:640]
    checker = ((xx + yy) % 2).astype(np.float32)[..., None].repeat(3, axis=2)
    corners = np.array([[60.3, 50.2], [600.7, 75.1], [560.2, 430.6], [30.9, 400.4]])
    size = (100, 75)  # about 5x smaller than the quad
    assert minification(texture_to_reference(corners, size), size) > 4
    assert supersample_factor(corners, size) >= 5
    tex = reproject(checker, corners, size)
    assert abs(float(tex.mean()) - 0.5) < 0.01
    assert float(tex.std()) * 255 < 3.0
    aliased = reproject(checker, corners, size, max_supersample=1)
    assert float(aliased.std()) * 255 > 20.0


def test_magnification_does_not_supersample():
    assert supersample_factor(TILTED, (400, 300)) == 1


def test_degenerate_quad_is_a_stage_error(tmp_path):
    img = smooth_texture(64, 48)
    with pytest.raises(StageError):
        run_stage(tmp_path, img, np.full((4, 2), np.nan), 1.0)
    with pytest.raises(StageError):
        run_stage(tmp_path, img, TILTED, 0.0)


def test_texture_outside_the_image_is_marked_invalid(tmp_path):
    img = smooth_texture(64, 48)
    corners = np.array([[-20.5, -0.5], [63.5, -0.5], [63.5, 47.5], [-20.5, 47.5]])
    texture, ctx = run_stage(tmp_path, img, corners, 84 / 48, width=84)
    assert not texture.valid[:, :15].any() and texture.valid[:, 25:].all()
    assert ctx.warnings and ctx.record["outside_image_fraction"] > 0.2
