"""plugins/composite/resample.py: warp kernels against analytic truth, the anti-ringing clamp
against its per-pixel definition, the prefilter against aliasing, bilinear against
warp_to_reference."""

from __future__ import annotations

import numpy as np
import pytest

from difftex.geometry import warp_to_reference
from difftex.plugins.composite.resample import (
    clamp_to_neighbourhood,
    clamp_to_neighbourhood_reference,
    minification_map,
    prefilter_levels,
    source_points,
    warp_image,
)

#: a mild perspective warp (source -> destination), magnifying slightly, near 1:1
H_MILD = np.array([[1.03, 0.04, 3.2], [-0.03, 1.01, 2.7], [2e-5, -1e-5, 1.0]])


def band_limited(xs, ys):
    """A smooth 3-channel texture whose highest frequency (0.3 cycles/px) is below Nyquist."""
    f = [(0.11, 0.07, 0.3), (0.23, -0.17, 1.1), (0.05, 0.29, 2.0)]
    out = []
    for c in range(3):
        v = 0.5
        for k, (fx, fy, ph) in enumerate(f):
            v = v + 0.12 * np.sin(2 * np.pi * (fx * xs + fy * ys) + ph + c * (k + 1))
        out.append(v)
    return np.stack(out, axis=-1).astype(np.float32)


def source_image(w=160, h=120):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return band_limited(xs, ys)


def analytic_warp(H, dsize):
    w, h = dsize
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    qx, qy = source_points(H, xs, ys)
    return band_limited(qx, qy)


def test_bilinear_is_warp_to_reference_byte_for_byte():
    src = source_image()
    for H in (H_MILD, np.eye(3), np.array([[0.4, 0.1, 5], [0.0, 0.45, 3], [1e-4, 0, 1]])):
        expected, expected_valid = warp_to_reference(src, H, (150, 110))
        for prefilter in (
            (False, True) if np.allclose(H, H_MILD) or np.allclose(H, np.eye(3)) else (False,)
        ):
            got, valid = warp_image(src, H, (150, 110), "bilinear", prefilter=prefilter)
            assert got.dtype == np.float32
            assert got.tobytes() == expected.tobytes()
            np.testing.assert_array_equal(valid, expected_valid)


@pytest.mark.parametrize("kernel", ["bicubic", "lanczos", "sharp"])
def test_longer_kernels_beat_bilinear_on_a_band_limited_texture(kernel):
    src = source_image()
    truth = analytic_warp(H_MILD, (150, 110))
    base, valid = warp_image(src, H_MILD, (150, 110), "bilinear")
    got, valid_k = warp_image(src, H_MILD, (150, 110), kernel)
    np.testing.assert_array_equal(valid, valid_k)
    inner = valid.copy()
    inner[:6], inner[-6:], inner[:, :6], inner[:, -6:] = False, False, False, False
    err_bilinear = float(np.mean((base - truth)[inner] ** 2))
    err = float(np.mean((got - truth)[inner] ** 2))
    assert err_bilinear > 1e-4  # bilinear visibly blurs 0.3 cycles/px
    limit = {"bicubic": 0.3, "lanczos": 0.1, "sharp": 0.2}[kernel]
    assert err < limit * err_bilinear, (err, err_bilinear)
    assert not got[~valid].any()  # non-bilinear results are 0 where not valid


def step_source(w=64, h=48):
    src = np.full((h, w, 3), 0.2, np.float32)
    src[:, w // 2 :] = 0.8
    return src


def test_sharp_never_overshoots_a_step_edge_and_lanczos_does():
    src = step_source()
    # a subpixel shift plus a slight rotation: every sample falls between source pixels
    H = np.array([[1.0, 0.02, 0.37], [-0.02, 1.0, 0.41], [0.0, 0.0, 1.0]])
    lanczos, valid = warp_image(src, H, (64, 48), "lanczos", prefilter=False)
    sharp, _ = warp_image(src, H, (64, 48), "sharp", prefilter=False)
    assert lanczos[valid].max() > 0.8 + 0.02 and lanczos[valid].min() < 0.2 - 0.02
    assert sharp[valid].max() <= 0.8 + 1e-6 and sharp[valid].min() >= 0.2 - 1e-6
    # and every sharp value lies in its own 2 x 2 neighbourhood's range
    ref = clamp_to_neighbourhood_reference(lanczos, src, H)
    np.testing.assert_array_equal(sharp[valid], ref[valid])
    # away from the edge both equal the flat value
    assert np.abs(sharp[valid][:, 0] - np.where(lanczos[valid][:, 0] > 0.5, 0.8, 0.2)).min() < 1e-6


def test_fast_clamp_equals_the_per_pixel_reference():
    rng = np.random.default_rng(3)
    src = rng.random((30, 40, 3)).astype(np.float32)
    values = rng.random((25, 36, 3)).astype(np.float32) * 1.4 - 0.2
    for H in (
        np.array([[0.9, 0.1, -2.3], [-0.05, 1.1, 1.7], [1e-3, -5e-4, 1.0]]),
        np.array([[1.7, 0.0, 0.5], [0.0, 1.7, 0.5], [0.0, 0.0, 1.0]]),  # integer-ish points
    ):
        fast = clamp_to_neighbourhood(values, src, H)
        slow = clamp_to_neighbourhood_reference(values, src, H)
        np.testing.assert_array_equal(fast, slow)
        # rows of a band: r0 offsets the destination rows
        band = clamp_to_neighbourhood(values[5:12], src, H, r0=5)
        np.testing.assert_array_equal(band, slow[5:12])
        assert (fast != values).mean() > 0.2  # the clamp does act


def test_prefilter_removes_aliasing_under_3x_minification():
    # a 0.4 cycles/px grating (below Nyquist in the source, far above it after 3x shrinking)
    h, w = 180, 240
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    grating = (0.5 + 0.4 * np.sin(2 * np.pi * 0.4 * xs)).astype(np.float32)
    src = np.repeat(grating[..., None], 3, axis=2)
    H = np.array([[1 / 3, 0, 0], [0, 1 / 3, 0], [0, 0, 1.0]])
    for kernel in ("bilinear", "sharp", "lanczos"):
        raw, valid = warp_image(src, H, (78, 58), kernel, prefilter=False)
        pre, _ = warp_image(src, H, (78, 58), kernel, prefilter=True)
        # the truth is flat 0.5: what remains is alias
        alias_raw = float(np.std(raw[valid]))
        alias_pre = float(np.std(pre[valid]))
        assert alias_raw > 0.15, kernel
        assert alias_pre < 0.25 * alias_raw, (kernel, alias_pre, alias_raw)
        assert abs(float(pre[valid].mean()) - 0.5) < 0.02


def test_prefilter_levels_follow_the_jacobian():
    src_shape = (480, 640, 3)
    assert prefilter_levels(np.eye(3), src_shape, (640, 480)) == ()
    assert prefilter_levels(H_MILD, src_shape, (640, 480)) == ()  # magnifies: no blur
    half = np.diag([0.5, 0.5, 1.0])
    (level,) = prefilter_levels(half, src_shape, (320, 240))
    assert level == pytest.approx(0.5 * np.sqrt(3.0))
    # a strong tilt: from 1:1 at the top to 4:1 at the bottom of the destination
    tilt = np.linalg.inv(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -0.5 / 480, 1.0]]))
    levels = prefilter_levels(tilt, (1000, 1300, 3), (640, 480))
    assert levels[0] == 0.0 and len(levels) >= 3
    assert all(b <= 2 * a + 1e-9 for a, b in zip(levels[1:], levels[2:]))
    m = minification_map(tilt, np.array([0.0, 0.0]), np.array([0.0, 479.0]))
    assert m[0] == pytest.approx(1.0, abs=0.01) and m[1] > 3.5


def test_tilted_warp_blurs_where_it_minifies():
    # a strongly varying minification: blur only where the warp shrinks
    src = source_image(420, 420)
    tilt = np.linalg.inv(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -0.5 / 200, 1.0]]))
    pre, valid = warp_image(src, tilt, (200, 200), "sharp", prefilter=True)
    raw, _ = warp_image(src, tilt, (200, 200), "sharp", prefilter=False)
    rows = np.where(valid.all(axis=1))[0]
    assert rows.size > 50
    # near the top-left corner (1:1) nothing is blurred; further down the blur takes out detail
    top = rows[:5]
    np.testing.assert_allclose(pre[top, :15], raw[top, :15], atol=1e-6)
    assert np.abs(pre[top, 100:] - raw[top, 100:]).max() > 1e-3
    diff_rows = np.abs(pre - raw).mean(axis=(1, 2))[rows]
    assert diff_rows[-10:].mean() > 5 * diff_rows[:10].mean() + 1e-4


def test_unknown_kernel_is_refused():
    with pytest.raises(ValueError, match="kernel must be one of"):
        warp_image(source_image(), np.eye(3), (10, 10), "nearest")


def test_band_loader_warps_with_the_kernel_alike_in_every_band(tmp_path):
    from helpers import write_capture

    from difftex.capture import open_capture
    from difftex.plugins.composite.bands import BandLoader, FramePlan
    from difftex.plugins.composite.exposure import ToneCurve

    capture = open_capture(write_capture(tmp_path / "cap", n_frames=2, size=(64, 48)))
    # frame 1 shrinks by 1.6 onto the reference: the prefilter blurs it
    H = np.array([[0.62, 0.02, 4.0], [-0.01, 0.6, 3.0], [1e-4, 0.0, 1.0]])
    tone = ToneCurve("srgb")

    def loader(kernel):
        plans = [FramePlan(0, np.eye(3)), FramePlan(1, H)]
        return BandLoader(capture, plans, tone, 0.0, keep_frames=True, kernel=kernel)

    linear = tone.to_linear(capture.load(1))
    whole = loader("sharp").band(0, 48)
    expected, ok = warp_image(linear, H, (64, 48), "sharp")
    np.testing.assert_array_equal(whole[1][1], ok)
    np.testing.assert_allclose(whole[0][1], expected, atol=1e-6)
    sharp = loader("sharp")
    top, bottom = sharp.band(0, 20), sharp.band(20, 48)
    np.testing.assert_allclose(np.concatenate([top[0], bottom[0]], axis=1), whole[0], atol=1e-5)
    bilinear = loader("bilinear").band(0, 48)
    reference, _ = warp_to_reference(linear, H, (64, 48))
    assert bilinear[0][1].tobytes() == reference.tobytes()
    assert np.abs(bilinear[0][1] - whole[0][1])[ok].mean() > 1e-3
    with pytest.raises(ValueError, match="kernel must be one of"):
        loader("cubic")


# --------------------------------------------------------------------------- the min compositors

#: frame -> reference homographies of a 96x72 capture (frame 0 is the reference); frame 2 shrinks
HOMS = {
    0: np.eye(3),
    1: np.array([[1.02, 0.03, -2.5], [-0.02, 0.99, 1.7], [1e-4, -5e-5, 1.0]]),
    2: np.array([[0.7, 0.01, 12.0], [0.0, 0.72, 9.0], [2e-4, 0.0, 1.0]]),
    3: np.array([[0.98, -0.04, 3.1], [0.03, 1.01, -2.2], [-1e-4, 1e-4, 1.0]]),
}


def min_inputs(tmp_path):
    from helpers import write_capture

    from difftex.artifacts import Alignment, Scores
    from difftex.capture import open_capture

    capture = open_capture(write_capture(tmp_path / "cap", n_frames=4, size=(96, 72)))
    alignment = Alignment(homographies=dict(HOMS))
    scores = Scores(ncc={i: 0.9 for i in HOMS}, kept=list(HOMS))
    return {"capture": capture, "alignment": alignment, "scores": scores}


def run_min(cls, inputs, **params):
    from difftex.stage import StageContext

    ctx = StageContext("composite", cls.defaults() | params, seed=0)
    return ctx, cls().run(ctx, **inputs)["diffuse"]


@pytest.mark.parametrize("kernel", ["bicubic", "lanczos", "sharp"])
def test_compositor_min_warps_with_the_kernel(tmp_path, kernel):
    from difftex.plugins.composite.minimum import MinCompositor, composite_min

    inputs = min_inputs(tmp_path)
    capture = inputs["capture"]
    ctx, out = run_min(MinCompositor, inputs, kernel=kernel)
    size = (capture.width, capture.height)
    expected, covered = composite_min(
        warp_image(capture.load(i), HOMS[i], size, kernel) for i in HOMS
    )
    np.testing.assert_array_equal(out.pixels, expected)
    np.testing.assert_array_equal(out.valid, covered)
    assert ctx.record["warp_kernel"] == kernel
    _, bilinear = run_min(MinCompositor, inputs)
    assert np.abs(bilinear.pixels - out.pixels).mean() > 1e-3


@pytest.mark.parametrize("kernel", ["bicubic", "sharp"])
def test_compositor_min_opencl_equals_compositor_min_with_the_kernel(ocl, tmp_path, kernel):
    from difftex.plugins.composite.minimum import MinCompositor
    from difftex.plugins.composite.minimum_opencl import MinOpenclCompositor

    inputs = min_inputs(tmp_path)
    _, ref = run_min(MinCompositor, inputs, kernel=kernel)
    ctx, out = run_min(MinOpenclCompositor, inputs, kernel=kernel)
    np.testing.assert_array_equal(out.valid, ref.valid)
    np.testing.assert_allclose(out.pixels, ref.pixels, atol=1e-6)
    assert ctx.record["warp_kernel"] == kernel
    assert ctx.record["opencl_device"] == ocl.description
    # with feathering too: the seam pre-pass runs on the kernel's warps
    _, ref_f = run_min(MinCompositor, inputs, kernel=kernel, feather_px=4)
    _, out_f = run_min(MinOpenclCompositor, inputs, kernel=kernel, feather_px=4)
    np.testing.assert_allclose(out_f.pixels, ref_f.pixels, atol=1e-6)
