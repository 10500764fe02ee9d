"""The EMG envelope kernel (plugins/composite/kernels/emg.cl) against the numpy reference
``emg_envelope``, and compositor.robust_min_opencl against compositor.robust_min.

Synthetic stacks: per (pixel, channel) a diffuse value, per sample Gaussian noise of its own
sd, exponential glare, a few dark outliers (a seam, a dead pixel), invalid samples and
resolution weights; glare/noise ratios from 1e-3 (Gaussian limit) to 1e3 (minimum-like), and
pixels no sample covers.

Tolerance, double (the default where the device has cl_khr_fp64): 1e-4 linear (0.026 8-bit
levels at linear 1, 0.33 in the darkest sRGB segment, where the slope is 12.92); measured on
PoCL 3.0 (CPU): at most 7e-7, from the kernel's early stop (once every lane's Newton step is
below 1e-4 of its noise sd, where the reference runs all its iterations).
Float (devices without fp64): almost every element within 1e-5; the few worst, up to 1.3e-4
measured, are pixels whose 12 damped steps have not converged yet (a far low seed sliding up
at the step limit), where a rounding difference early on moves where the 12th step lands;
with more iterations both converge to the same value. Asserted: max 5e-4, and at most 0.2 %
of the elements beyond 1e-5.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from difftex import opencl
from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.plugins.composite.emg import emg_envelope
from difftex.plugins.composite.robust import RobustMinCompositor
from difftex.plugins.composite.robust_opencl import (
    RobustMinOpenclCompositor,
    emg_envelope_opencl,
    has_fp64,
)
from difftex.stage import StageContext

cl = pytest.importorskip("pyopencl")
TOLERANCE = 1e-4  # linear, double kernel
FLOAT_TOLERANCE = 5e-4  # linear, float kernel: worst element
FLOAT_CLOSE = 1e-5  # linear, float kernel: all but FLOAT_OUTLIERS of the elements
FLOAT_OUTLIERS = 0.002
LEVEL = 1 / 255
RENDER_FIXTURES = {"simulated"}  # a Mitsuba capture (tests/conftest.py marks its users)


def synthetic_stack(
    n=13, h=23, w=29, c=3, *, glare_to_noise=1.0, seed=0, weighted=True, outliers=0.04, invalid=0.15
):
    """(stack, valid, sigma, glare, start, weights) as emg_composite passes them; h * w * c
    is not a multiple of the kernel's vector width, so the last work item is partial."""
    rng = np.random.default_rng(seed)
    diffuse = rng.uniform(0.01, 0.7, (h, w, c))
    sigma = rng.uniform(0.002, 0.012, (n, h, w, c))
    glare = glare_to_noise * 0.006 * rng.uniform(0.3, 2.0, (h, w, c))
    stack = (
        diffuse[None]
        + rng.exponential(1.0, (n, h, w, c)) * glare[None]
        + sigma * rng.standard_normal((n, h, w, c))
    )
    dark = rng.random((n, h, w)) < outliers
    stack[dark] -= rng.uniform(0.05, 0.4, (int(dark.sum()), 1))
    valid = rng.random((n, h, w)) >= invalid
    valid[:, :3, :4] = False  # pixels no sample covers
    stack[~valid] = np.nan  # never read: the reference masks them
    weights = rng.uniform(0.05, 1.0, (n, h, w)).astype(np.float32) if weighted else None
    lowest = np.where(valid[..., None], stack, np.inf).min(axis=0)
    start = np.where(np.isfinite(lowest), lowest, 0.0)
    f32 = np.float32
    return (
        stack.astype(f32),
        valid,
        sigma.astype(f32),
        glare.astype(f32),
        start.astype(f32),
        weights,
    )


def assert_agrees(got, ref, use_double, what=""):
    diff = np.abs(got.astype(np.float64) - ref)
    if use_double:
        assert diff.max() <= TOLERANCE, what
    else:
        assert diff.max() <= FLOAT_TOLERANCE, what
        assert (diff > FLOAT_CLOSE).mean() <= FLOAT_OUTLIERS, what


@pytest.fixture(params=["double", "float"])
def use_double(request, ocl):
    wanted = request.param == "double"
    if wanted and not has_fp64(ocl):
        pytest.skip("the device has no cl_khr_fp64")
    return wanted


@pytest.mark.parametrize("glare_to_noise", [1e-3, 0.3, 1.0, 10.0, 1e3])
def test_kernel_matches_the_reference(ocl, use_double, glare_to_noise):
    args = synthetic_stack(glare_to_noise=glare_to_noise, seed=int(glare_to_noise * 7) % 97)
    ref = emg_envelope(*args)
    got = emg_envelope_opencl(ocl, *args, use_double=use_double)
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert np.isfinite(got).all()
    assert_agrees(got, ref, use_double)
    # the estimate moved from the start (the lowest sample) wherever samples exist: the test
    # compares iterations that did something
    covered = args[1].any(axis=0)
    assert np.median(np.abs(ref - args[4])[covered]) > 1e-3


def test_one_sd_map_shared_by_every_sample(ocl, use_double):
    """A sigma broadcast over the samples (FrameNoise with unit gains) travels as one map:
    the same result as the same values written out per sample, and as the reference."""
    stack, valid, sigma, glare, start, weights = synthetic_stack(seed=11)
    shared = np.broadcast_to(sigma[0], sigma.shape)
    assert shared.strides[0] == 0
    got = emg_envelope_opencl(
        ocl, stack, valid, shared, glare, start, weights, use_double=use_double
    )
    written_out = emg_envelope_opencl(
        ocl,
        stack,
        valid,
        np.ascontiguousarray(shared),
        glare,
        start,
        weights,
        use_double=use_double,
    )
    assert np.array_equal(got, written_out)
    ref = emg_envelope(stack, valid, shared, glare, start, weights)
    assert_agrees(got, ref, use_double)


def test_uncovered_pixels_keep_their_start(ocl, use_double):
    stack, valid, sigma, glare, start, weights = synthetic_stack(seed=3)
    start[:3, :4] = 0.25
    got = emg_envelope_opencl(
        ocl, stack, valid, sigma, glare, start, weights, use_double=use_double
    )
    assert np.all(got[:3, :4] == 0.25)


def test_without_weights_outlier_sigma_and_iterations(ocl, use_double):
    """No weights (valid samples weigh 1), a looser outlier floor, fewer iterations, and a
    single channel."""
    args = synthetic_stack(n=7, h=17, w=19, c=1, weighted=False, seed=5, outliers=0.1)
    for kwargs in ({}, {"outlier_sigma": 2.5}, {"iterations": 3}):
        ref = emg_envelope(*args, **kwargs)
        got = emg_envelope_opencl(ocl, *args, **kwargs, use_double=use_double)
        assert_agrees(got, ref, use_double, kwargs)


def test_dark_outliers_do_not_drag_the_estimate(ocl):
    """A pixel with 9 clean samples around 0.4 and one at 0.05: both give about 0.4."""
    n = 10
    stack = (
        np.full((n, 1, 1, 1), 0.4, np.float32)
        + np.linspace(-0.004, 0.004, n, dtype=np.float32)[:, None, None, None]
    )
    stack[0] = 0.05
    valid = np.ones((n, 1, 1), bool)
    sigma = np.full(stack.shape, 0.004, np.float32)
    glare = np.full((1, 1, 1), 1e-4, np.float32)
    start = np.full((1, 1, 1), 0.39, np.float32)
    got = emg_envelope_opencl(ocl, stack, valid, sigma, glare, start)
    assert got[0, 0, 0] == pytest.approx(0.4, abs=0.002)
    assert got[0, 0, 0] == pytest.approx(
        emg_envelope(stack, valid, sigma, glare, start)[0, 0, 0], abs=TOLERANCE
    )


def test_double_log_ndtr_and_mills_ratio_match_scipy(ocl):
    """The double kernel's log Phi(z) and phi(z) / Phi(z) (W. J. Cody's erfc / erfcx
    rationals, kernel ``log_ndtr_ratio``) against scipy's log_ndtr and erfcx (S. G. Johnson's
    Faddeeva code) over z in [-1e9, 1e3], dense on [-40, 40]; phi / Phi with the reference's
    constant exp(-0.9189385) for 1 / sqrt(2 pi). Measured on PoCL 3.0 (CPU): log Phi 6.4e-16
    relative (z < 0), 2.8e-16 absolute (z >= 0); phi / Phi 1.1e-15 relative. A wrong digit in
    a coefficient shows as 1e-12 or more."""
    from scipy.special import erfcx, log_ndtr, ndtr

    from difftex.plugins.composite.robust_opencl import KERNEL_FILE

    if not has_fp64(ocl):
        pytest.skip("the device has no cl_khr_fp64")
    program = opencl.build_program(
        ocl, opencl.kernel_source("difftex.plugins.composite", KERNEL_FILE), ("-DUSE_DOUBLE",)
    )
    z = np.concatenate(
        [
            np.linspace(-40.0, 40.0, 200_000),
            -np.geomspace(40.0, 1e9, 4000),
            np.geomspace(40.0, 1e3, 4000),
        ]
    )
    log_cdf, ratio = np.empty_like(z), np.empty_like(z)
    buffers = [
        opencl.input_buffer(ocl, z),
        opencl.output_buffer(ocl, log_cdf),
        opencl.output_buffer(ocl, ratio),
    ]
    opencl.get_kernel(program, "log_ndtr_ratio")(ocl.queue, (z.size // 4,), None, *buffers)
    opencl.fetch(ocl, buffers[1], log_cdf)
    opencl.fetch(ocl, buffers[2], ratio)
    negative = z < 0
    expected = log_ndtr(z)
    assert np.all(np.abs(log_cdf - expected)[negative] <= 4e-15 * -expected[negative])
    assert np.abs(log_cdf - expected)[~negative].max() <= 1e-15
    c = np.exp(-0.9189385)
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        expected = np.where(
            negative, 2 * c / erfcx(-z / np.sqrt(2)), c * np.exp(-0.5 * z * z) / ndtr(z)
        )
    normal = expected > 1e-290  # z < 36.6; beyond, near subnormal
    assert normal[z < 36].all()
    assert np.abs(ratio[normal] / expected[normal] - 1).max() <= 4e-15
    assert np.all(ratio[~normal] <= 1.01e-290)


# --------------------------------------------------------------------------- the stage


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A 160x120 studio capture with 4 frames besides the reference, aligned by its truth."""
    from difftex.simulator.testing import make_capture

    root = make_capture(
        tmp_path_factory.mktemp("emg") / "capture",
        "studio",
        camera__width=160,
        camera__height=120,
        trajectory__frames=4,
    )
    capture = open_capture(root)
    truth = yaml.safe_load((root / "ground_truth" / "truth.yaml").read_text())
    homographies = {i: np.array(f["homography"], np.float64) for i, f in enumerate(truth["frames"])}
    n = len(capture.frames)
    inputs = {
        "capture": capture,
        "alignment": Alignment(homographies=homographies),
        "scores": Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n))),
    }
    return root, inputs


def run_stage(cls, inputs, **params):
    ctx = StageContext("composite", cls.defaults() | params, seed=0)
    return ctx, cls().run(ctx, **inputs)


def test_stage_matches_compositor_robust_min(ocl, simulated):
    _, inputs = simulated
    ctx, out = run_stage(RobustMinOpenclCompositor, inputs)
    ref_ctx, ref = run_stage(RobustMinCompositor, inputs)
    assert set(out) == set(ref) == {"diffuse", "diffuse_flat", "confidence"}
    for slot in ("diffuse", "diffuse_flat"):
        np.testing.assert_array_equal(out[slot].valid, ref[slot].valid)
        assert np.abs(out[slot].pixels - ref[slot].pixels).max() <= 0.05 * LEVEL, slot
    # a frame agrees within k sd: only a value on that boundary could flip it
    flipped = np.abs(out["confidence"].pixels - ref["confidence"].pixels).max(axis=2) > 0
    assert flipped.mean() <= 1e-3
    assert ctx.record["opencl_device"] == ocl.description
    assert ctx.record["kernel"] == "emg.cl:emg_envelope"
    assert ctx.record["confidence_mean"] == pytest.approx(
        ref_ctx.record["confidence_mean"], abs=1e-3
    )
    assert not [w for w in ctx.warnings if "OpenCL" in w]
    assert out["diffuse"].info["compositor"] == "compositor.robust_min_opencl"


def test_stage_declares_the_parent_params_and_the_opencl_ones():
    names = [p.name for p in RobustMinOpenclCompositor.params]
    assert names == [p.name for p in RobustMinCompositor.params] + ["device", "strict"]
    assert RobustMinOpenclCompositor.name == "compositor.robust_min_opencl"


def hide_opencl(monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])


def test_without_opencl_the_stage_is_robust_min_with_one_warning(simulated, monkeypatch):
    _, inputs = simulated
    hide_opencl(monkeypatch)
    ctx, out = run_stage(RobustMinOpenclCompositor, inputs)
    _, ref = run_stage(RobustMinCompositor, inputs)
    for slot in ("diffuse", "diffuse_flat", "confidence"):
        np.testing.assert_array_equal(out[slot].pixels, ref[slot].pixels)
    fallback = [w for w in ctx.warnings if "OpenCL" in w]
    assert len(fallback) == 1 and "reference implementation" in fallback[0]
    assert ctx.record["opencl_device"] is None


def test_without_opencl_strict_fails_naming_the_capture(simulated, monkeypatch):
    _, inputs = simulated
    hide_opencl(monkeypatch)
    with pytest.raises(StageError) as info:
        run_stage(RobustMinOpenclCompositor, inputs, strict=True)
    assert info.value.path.endswith("capture.yaml")
    assert "strict" in info.value.fix
