"""reprojector.opencl against the reference reprojector.warp: the same texture from one kernel,
and with ``footprint: texel`` an area filter sized per texel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from difftex import opencl
from difftex.artifacts import Image, Quad
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.plugins.reproject.warp import (
    WarpReprojector,
    reproject,
    supersample_factor,
    texture_coverage,
    texture_size,
)
from difftex.plugins.reproject.warp_opencl import (
    OpenclReprojector,
    lanczos4_table,
    reproject_opencl,
    spread_table,
)
from difftex.stage import StageContext

cl = pytest.importorskip("pyopencl")
W, H = 320, 240
LEVEL = 1 / 255
# a tilted sample: the default texture size minifies a little at the near edge (s = 2)
CORNERS = np.array([[40.3, 30.2], [280.7, 45.1], [270.2, 210.4], [50.5, 200.9]])
ASPECT = 4 / 3


def smooth_image(seed=0, sigma=1.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((H, W, 3)).astype(np.float32), (0, 0), sigma)
    return ((img - img.min()) / (img.max() - img.min())).astype(np.float32)


def stripes() -> np.ndarray:
    """Fine diagonal stripes (period 2.3 px) whose area average is a flat 0.5."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    s = 0.5 + 0.5 * np.sin(2 * np.pi * (xs + 0.37 * ys) / 2.3)
    return np.repeat(s[..., None], 3, axis=2).astype(np.float32)


def inner(a):
    return a[1:-1, 1:-1]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture")
    (root / "frames").mkdir()
    cv2.imwrite(str(root / "frames/0000.png"), np.full((H, W, 3), 128, np.uint8))
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "frames": [{"image": "frames/0000.png"}]})
    )
    return open_capture(root)


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
@pytest.mark.parametrize("size", [None, (300, 220), (120, 90), (40, 30)])
def test_texture_matches_reprojector_warp_within_a_level(ocl, interpolation, size):
    """Default size (supersampled 2x), magnified (1x), minified (3x, 7x)."""
    size = size or texture_size(CORNERS, ASPECT)
    image = smooth_image()
    texture, valid = reproject_opencl(ocl, image, CORNERS, size, interpolation)
    ref = reproject(image, CORNERS, size, interpolation)
    assert texture.shape == ref.shape == (size[1], size[0], 3)
    assert np.abs(inner(texture - ref)).max() < LEVEL
    np.testing.assert_array_equal(valid, texture_coverage(image.shape, CORNERS, size))


def test_default_size_supersamples_like_the_reference(ocl):
    size = texture_size(CORNERS, ASPECT)
    assert supersample_factor(CORNERS, size) == 2  # the case the test above covers


def white_noise(seed=5) -> np.ndarray:
    """Independent pixels: a 1/32 px shift of a sample point moves Lanczos by several levels."""
    return np.random.default_rng(seed).random((H, W, 3)).astype(np.float32)


@pytest.mark.parametrize("size", [(300, 220), None, (120, 90)])
@pytest.mark.parametrize("pattern", ["smooth", "noise"])
def test_lanczos_matches_reprojector_warp_within_a_level_everywhere(ocl, size, pattern):
    """OpenCV rounds Lanczos sample points to 1/32 pixel in double precision; the kernel maps
    them in float-float, so even white noise (where a 1/32 px flip costs several levels) stays
    within a level on every texel off the 1-px border (magnified 1x, default 2x, minified 3x)."""
    size = size or texture_size(CORNERS, ASPECT)
    image = smooth_image(sigma=1.0) if pattern == "smooth" else white_noise()
    texture, _ = reproject_opencl(ocl, image, CORNERS, size, "lanczos")
    ref = reproject(image, CORNERS, size, "lanczos")
    diff = inner(np.abs(texture - ref).max(axis=2))
    assert diff.max() < LEVEL, (np.mean(diff >= LEVEL), diff.max() / LEVEL)
    shifted = reproject(image, CORNERS + [1 / 32, 0.0], size, "lanczos")
    assert np.abs(inner(shifted - ref)).max() > LEVEL or pattern == "smooth"


def test_lanczos_table_is_opencvs(ocl):
    """A 1/32 px shift of a step edge gives exactly OpenCV's Lanczos values."""
    table = lanczos4_table()
    np.testing.assert_allclose(table.sum(axis=1), 1.0, atol=1e-6)
    spread = spread_table(table)  # the kernel's layout: tap t's weight on floats 3t .. 3t + 2
    assert spread.shape == (32, 24)
    np.testing.assert_array_equal(spread.reshape(32, 8, 3), np.repeat(table[:, :, None], 3, 2))
    step = np.zeros((16, 48, 3), np.float32)
    step[:, 24:] = 1.0
    full = np.array([[-0.5, -0.5], [47.5, -0.5], [47.5, 15.5], [-0.5, 15.5]])
    for shift in (1 / 32, 3 / 64, 5 / 32):
        corners = full + [shift, 0.0]
        texture, _ = reproject_opencl(ocl, step, corners, (48, 16), "lanczos")
        np.testing.assert_allclose(
            texture, reproject(step, corners, (48, 16), "lanczos"), atol=1e-6
        )


def test_outside_the_image_the_border_is_repeated_like_the_reference(ocl):
    corners = CORNERS - [60.0, 50.0]
    size = texture_size(corners, ASPECT)
    image = smooth_image(1)
    texture, valid = reproject_opencl(ocl, image, corners, size, "cubic")
    assert 0.7 < valid.mean() < 0.95
    np.testing.assert_array_equal(valid, texture_coverage(image.shape, corners, size))
    assert np.abs(inner(texture - reproject(image, corners, size, "cubic"))).max() < LEVEL


@pytest.mark.parametrize("interpolation", ["linear", "cubic", "lanczos"])
@pytest.mark.parametrize("size", [None, (300, 220)])
def test_quad_over_the_right_and_bottom_edges_matches_the_reference(ocl, interpolation, size):
    """The kernel reads a row of taps as whole float8 chunks where they fit in the image and
    clamps tap by tap where they do not: texels on both sides of that boundary, and beyond the
    image, still match the reference (2x supersampled and magnified)."""
    corners = CORNERS + [70.0, 45.0]
    size = size or texture_size(corners, ASPECT)
    image = smooth_image(2, sigma=1.0)
    texture, valid = reproject_opencl(ocl, image, corners, size, interpolation)
    ref = reproject(image, corners, size, interpolation)
    assert 0.6 < valid.mean() < 0.95
    assert np.abs(inner(texture - ref)).max() < LEVEL


@pytest.mark.parametrize("interpolation", ["linear", "cubic", "lanczos"])
def test_image_narrower_than_a_row_of_taps_is_border_replicated(ocl, interpolation):
    """A 5 x 4 image is narrower than a row of bicubic or Lanczos taps: every sample takes the
    clamped path, and the result is still the reference's."""
    image = smooth_image(3)[100:104, 100:105]
    corners = np.array([[-0.3, -0.6], [4.8, -0.2], [4.6, 3.3], [-0.5, 3.1]])
    texture, _ = reproject_opencl(ocl, image, corners, (9, 7), interpolation)
    np.testing.assert_allclose(
        texture, reproject(image, corners, (9, 7), interpolation), atol=LEVEL / 4
    )


def test_texel_footprint_is_one_sample_where_the_texture_magnifies(ocl):
    """Where every texel spans less than a pixel, footprint=texel is the plain (s=1) warp even
    though the reference would supersample nothing either; at the default size it is sharper
    than the reference's 2x2 average yet still within a few levels on a smooth image."""
    image = smooth_image()
    texture, _ = reproject_opencl(ocl, image, CORNERS, (300, 220), "cubic", footprint="texel")
    assert np.abs(inner(texture - reproject(image, CORNERS, (300, 220), "cubic"))).max() < LEVEL
    size = texture_size(CORNERS, ASPECT)
    texel, _ = reproject_opencl(ocl, image, CORNERS, size, "cubic", footprint="texel")
    single = reproject(image, CORNERS, size, "cubic", max_supersample=1)
    averaged = reproject(image, CORNERS, size, "cubic")
    assert np.abs(inner(texel - single)).mean() < np.abs(inner(averaged - single)).mean()


def test_texel_footprint_removes_aliasing_of_fine_stripes(ocl):
    """Minified 5x: one sample per texel (no filter) leaves strong moire; the per-texel area
    filter brings it near the flat 0.5 average, like the reference's 5x supersampling."""
    image = stripes()
    size = (56, 42)
    aliased = reproject(image, CORNERS, size, "linear", max_supersample=1)
    texel, _ = reproject_opencl(ocl, image, CORNERS, size, "linear", footprint="texel")
    reference = reproject(image, CORNERS, size, "linear")

    def rms(t):
        return float(np.sqrt(np.mean((inner(t) - 0.5) ** 2)))

    assert rms(aliased) > 0.15
    assert rms(texel) < 0.05
    assert rms(texel) < 1.5 * rms(reference)


def test_anisotropic_squeeze_blurs_only_along_the_squeezed_axis(ocl):
    """A texture squeezed 4x horizontally only: vertical detail survives per texel, while the
    reference's single factor averages 4 x 4 samples and blurs it."""
    ys = np.arange(H, dtype=np.float32)[:, None]
    rows = np.repeat((0.5 + 0.45 * np.sin(2 * np.pi * ys / 3.0))[:, :, None], 3, axis=2)
    image = np.broadcast_to(rows, (H, W, 3)).astype(np.float32)
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    size = (W // 4, H)
    texel, _ = reproject_opencl(ocl, image, corners, size, "linear", footprint="texel")
    reference = reproject(image, corners, size, "linear")
    truth = np.broadcast_to(rows[:, :1], texel.shape)
    assert np.abs(inner(texel - truth)).max() < 0.01
    assert np.abs(inner(reference - truth)).max() > 0.05


def stage_run(stage, capture, image, params=None, corners=CORNERS):
    ctx = StageContext("reproject", params=stage.defaults() | (params or {}), seed=0)
    out = stage.run(
        ctx, capture=capture, diffuse=Image(pixels=image), quad=Quad(corners=corners, aspect=ASPECT)
    )
    return ctx, out["texture"]


def test_stage_matches_reprojector_warp(ocl, capture):
    image = smooth_image()
    ctx, texture = stage_run(OpenclReprojector(), capture, image)
    ref_ctx, ref = stage_run(WarpReprojector(), capture, image)
    assert np.abs(inner(texture.pixels - ref.pixels)).max() < LEVEL
    np.testing.assert_array_equal(texture.valid, ref.valid)
    for key in ("texture_size", "supersample", "minification", "outside_image_fraction"):
        assert ctx.record[key] == ref_ctx.record[key]
    assert ctx.record["opencl_device"] == ocl.description
    assert set(WarpReprojector.defaults()) < set(OpenclReprojector.defaults())


def test_stage_texel_footprint_records_its_grid(ocl, capture):
    ctx, texture = stage_run(
        OpenclReprojector(), capture, smooth_image(), {"footprint": "texel", "width": 60}
    )
    assert texture.pixels.shape == (45, 60, 3)
    low, high = ctx.record["texel_grid"]
    assert 1 <= low <= high <= 8 and high >= 4  # 60 texels across ~240 px: about 4 per texel


def test_stage_warns_when_the_quad_leaves_the_image(ocl, capture):
    ctx, _ = stage_run(OpenclReprojector(), capture, smooth_image(), corners=CORNERS - 60.0)
    assert any("outside the reference image" in w for w in ctx.warnings)


def test_degenerate_quad_is_a_stage_error(ocl, capture):
    with pytest.raises(StageError):
        stage_run(OpenclReprojector(), capture, smooth_image(), corners=np.full((4, 2), np.nan))


def test_without_opencl_the_stage_is_reprojector_warp_with_one_warning(capture, monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    image = smooth_image()
    ctx, texture = stage_run(OpenclReprojector(), capture, image)
    _, ref = stage_run(WarpReprojector(), capture, image)
    np.testing.assert_array_equal(texture.pixels, ref.pixels)
    fallback = [w for w in ctx.warnings if "OpenCL" in w]
    assert len(fallback) == 1 and "reference implementation" in fallback[0]


def test_without_opencl_strict_fails(capture, monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(StageError) as info:
        stage_run(OpenclReprojector(), capture, smooth_image(), {"strict": True})
    assert "strict" in info.value.fix
