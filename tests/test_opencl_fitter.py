"""fitter.annealing_opencl: parity with the numpy reference, determinism, fallback."""

from __future__ import annotations

import numpy as np
import pytest
from fitter_views import (
    corner_distances,
    fit,
    make_view,
    perturbed,
    reference_frame_refinement,
)

from difftex import opencl
from difftex.artifacts import Image
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import camera_from_world
from difftex.plugins.fit.annealing import Schedule, anneal_chain, initial_states, polish_state
from difftex.plugins.fit.annealing_opencl import AnnealingOpenclFitter, DeviceProblem, device_starts
from difftex.plugins.fit.rectangle import RectangleProblem
from difftex.plugins.fit.stage import AnnealingFitter
from difftex.plugins.segment.floodfill import FloodfillSegmenter
from difftex.stage import StageContext

needs_device = pytest.mark.skipif(
    opencl.get_context() is None, reason=f"no OpenCL device: {opencl.no_device_reason()}"
)

VIEWS = {
    "tilted": dict(tilt=40, yaw=25, angle=-0.2),
    "fronto": dict(tilt=0, angle=0.3),
    "notched": dict(tilt=30, angle=0.1, notch=(-0.02, 0.01, 0.02)),
}


@needs_device
def test_device_evaluation_matches_the_reference():
    view = make_view(**VIEWS["tilted"])
    problem = RectangleProblem.create(view.mask, view.K, camera_from_world(view.q))
    device = DeviceProblem(opencl.get_context(), problem)
    rng = np.random.default_rng(1)
    starts = [s for s in initial_states(problem, 7, rng) if s is not None]
    states = []
    for s in starts:
        for _ in range(60):
            c = np.array(s, dtype=np.float64)
            c[2:4] *= rng.uniform(0.5, 3.0, 2)
            c[4] += rng.normal(0, 0.05)
            c[:2] += rng.normal(0, 10, 2)
            states.append(c)
    states = np.array(states, np.float32).astype(np.float64)  # the device sees float32
    host = np.array([problem.evaluate(s) for s in states])
    dev = device.evaluate(states)
    assert 0.2 < np.mean(host > 0) < 0.9  # both outcomes are exercised
    assert np.mean((dev > 0) == (host > 0)) >= 0.99
    both = (dev > 0) & (host > 0)
    assert np.max(np.abs(dev[both] - host[both]) / host[both]) < 1e-4


@needs_device
@pytest.mark.parametrize("name", sorted(VIEWS))
def test_parity_with_the_reference(tmp_path, name):
    view = make_view(**VIEWS[name])
    ref, ref_ctx = fit(tmp_path / "ref", view)
    dev, dev_ctx = fit(tmp_path / "dev", view, AnnealingOpenclFitter, population=4)
    assert dev_ctx.record["device_chains"] == 28
    assert dev_ctx.record["area_px"] == pytest.approx(ref_ctx.record["area_px"], rel=0.01)
    d, _ = corner_distances(dev.corners, ref.corners)
    assert d.max() < 1.0, d
    assert dev.aspect == pytest.approx(ref.aspect, rel=0.01)


@needs_device
def test_reference_frame_coverage_refinement_as_the_reference_fitter(tmp_path):
    """The device fitter's cropped refinement on the reference frame: the same accuracy."""
    dev = reference_frame_refinement(tmp_path / "dev", AnnealingOpenclFitter, population=4)
    ref = reference_frame_refinement(tmp_path / "ref", AnnealingFitter)
    assert dev["default"][0].mean() > 0.15  # the eroded outline's bias (tests/test_fitter.py)
    assert dev["reference"][0].max() < 0.06, dev["reference"][0]
    assert dev["reference"][1]["image"] == ref["reference"][1]["image"]
    assert [e.get("estimator") for e in dev["reference"][1]["edges"]] == ["coverage"] * 4


@needs_device
def test_same_seed_same_result(tmp_path):
    view = make_view(**VIEWS["tilted"])
    a, ctx_a = fit(tmp_path / "a", view, AnnealingOpenclFitter, population=4, seed=5)
    b, ctx_b = fit(tmp_path / "b", view, AnnealingOpenclFitter, population=4, seed=5)
    np.testing.assert_array_equal(a.corners, b.corners)
    assert ctx_a.record["restart_areas"] == ctx_b.record["restart_areas"]


@needs_device
def test_device_starts_are_the_reference_starts():
    view = make_view(**VIEWS["notched"])
    problem = RectangleProblem.create(view.mask, view.K, camera_from_world(view.q))
    device = DeviceProblem(opencl.get_context(), problem)
    host = initial_states(problem, 7, np.random.default_rng(3))
    dev, areas = device_starts(device, 7, np.random.default_rng(3))
    for h, d, a in zip(host, dev, areas):
        assert problem.evaluate(h) > 0 and a > 0
        assert a == pytest.approx(problem.evaluate(h), rel=1e-3)
        np.testing.assert_allclose(d, h, rtol=1e-3, atol=1e-3)


@needs_device
@pytest.mark.parametrize("name", ["tilted", "notched"])
def test_device_polish_is_the_reference_polish(name):
    """The device's pushes and turns (float32) end where the reference's (float64) do; a
    PoCL miscompile once made every device push a no-op, which only this catches."""
    view = make_view(**VIEWS[name])
    problem = RectangleProblem.create(view.mask, view.K, camera_from_world(view.q))
    device = DeviceProblem(opencl.get_context(), problem)
    rng = np.random.default_rng(2)
    start = initial_states(problem, 2, rng)[1]
    state = anneal_chain(problem, start, Schedule(iterations=60), rng)[0]
    state = np.asarray(state, np.float32).astype(np.float64)  # what the device sees
    host = polish_state(problem, state)
    dev = device.polish(state)
    assert problem.evaluate(host) > problem.evaluate(state) * 1.005  # the polish matters
    assert device.evaluate([dev])[0] == pytest.approx(problem.evaluate(host), rel=2e-4)
    d, _ = corner_distances(problem.image_corners(dev)[0], problem.image_corners(host)[0])
    assert d.max() < 0.05, d


def scene_problem(sim_capture_factory, scene):
    """A simulated scene's capture, its true diffuse image and the segmenter's mask of it."""
    capture = open_capture(sim_capture_factory(scene))
    diffuse = Image(capture.truth.load("diffuse_reference"))
    ctx = StageContext("segment", FloodfillSegmenter.defaults(), seed=0)
    mask = FloodfillSegmenter().run(ctx, capture=capture, diffuse=diffuse)["mask"]
    return capture, diffuse, mask


@needs_device
@pytest.mark.parametrize("scene", ["studio", "featureless_plate", "two_materials"])
def test_parity_on_simulated_scenes(sim_capture_factory, scene):
    """The issue's bar: area within 1 % of the reference's, corners within 1 px, same seed
    same result (default parameters: refinement on)."""
    capture, diffuse, mask = scene_problem(sim_capture_factory, scene)
    quads = {}
    for cls in (AnnealingFitter, AnnealingOpenclFitter, AnnealingOpenclFitter):
        ctx = StageContext("fit", cls.defaults(), seed=0)
        quad = cls().run(ctx, capture=capture, diffuse=diffuse, mask=mask)["quad"]
        quads.setdefault(cls.name, []).append((quad, ctx.record))
    ((ref, ref_rec),) = quads["fitter.annealing"]
    (dev, dev_rec), (again, _) = quads["fitter.annealing_opencl"]
    assert dev_rec["device_chains"] > 0
    assert dev_rec["area_px"] == pytest.approx(ref_rec["area_px"], rel=0.01)
    assert dev_rec["polished_area"] >= dev_rec["annealed_area"]
    d, _ = corner_distances(dev.corners, ref.corners)
    assert d.max() < 1.0, d
    np.testing.assert_array_equal(again.corners, dev.corners)
    truth = capture.truth.material_corners
    assert corner_distances(dev.corners, truth)[0].max() < 1.5


@needs_device
def test_free_quad_on_the_device_fitter_as_on_the_reference(tmp_path):
    """A rectangle projected 5 degrees off misses a corner by 7-10 px on both fitters; the free
    quadrilateral (``refine_quad``, default) brings both to the same corners, sub-pixel."""
    view = make_view(tilt=40, yaw=10, angle=0.2, size=(640, 480), f=600.0)
    q = perturbed(view.q, 5.0, seed=3)
    ref, ref_ctx = fit(tmp_path / "ref", view, orientation=q)
    dev, dev_ctx = fit(tmp_path / "dev", view, AnnealingOpenclFitter, orientation=q, population=4)
    assert dev_ctx.record["device_chains"] == 28
    for ctx in (ref_ctx, dev_ctx):
        annealed = np.array(ctx.record["annealed_corners"])
        assert corner_distances(annealed, view.corners)[0].max() > 6.0
        assert ctx.record["refine"]["quad"]["accepted"] is True
    assert corner_distances(dev.corners, view.corners)[0].max() < 0.3
    d, _ = corner_distances(dev.corners, ref.corners)
    assert d.max() < 0.05, d


@needs_device
def test_population_never_loses_to_one_chain():
    view = make_view(**VIEWS["notched"])
    problem = RectangleProblem.create(view.mask, view.K, camera_from_world(view.q))
    device = DeviceProblem(opencl.get_context(), problem)
    starts = np.array([s for s in initial_states(problem, 7, np.random.default_rng(0))])
    one = device.anneal(starts, 1, Schedule(), 11)
    many = device.anneal(starts, 16, Schedule(), 11)
    # member 0 of every restart runs the same random stream in both runs
    np.testing.assert_allclose(many[1][:, 0], one[1][:, 0], rtol=1e-6)
    assert np.all(many[1].max(axis=1) >= one[1][:, 0] - 1e-3)
    assert many[1].max() > one[1].max() * 0.999


def test_without_a_device_it_warns_once_and_runs_the_reference(tmp_path):
    view = make_view(**VIEWS["fronto"])
    ref, _ = fit(tmp_path / "ref", view)
    got, ctx = fit(tmp_path / "dev", view, AnnealingOpenclFitter, device="none")
    assert len(ctx.warnings) == 1 and "reference" in ctx.warnings[0]
    assert ctx.record["device_chains"] == 0
    np.testing.assert_array_equal(got.corners, ref.corners)


def test_strict_without_a_device_is_a_stage_error(tmp_path):
    with pytest.raises(StageError, match="OpenCL"):
        fit(tmp_path, make_view(), AnnealingOpenclFitter, device="none", strict=True)


def test_reference_and_opencl_stages_share_parameters():
    ref = {p.name for p in AnnealingFitter.params}
    dev = {p.name for p in AnnealingOpenclFitter.params}
    assert ref <= dev and dev - ref == {"population", "device", "strict"}
    assert AnnealingOpenclFitter.defaults()["restarts"] == 7
    assert AnnealingOpenclFitter.defaults()["iterations"] == 200


def test_auto_population_gives_a_cpu_several_chains_per_restart():
    """One chain per restart ended 15 px short on featureless_plate's composite for 3 of 6
    seeds (a bay in the mask's outline); four never did. A GPU gets 32."""
    from types import SimpleNamespace

    from difftex.plugins.fit.annealing_opencl import MIN_CPU_POPULATION, auto_population

    def device(cpu, units):
        return SimpleNamespace(is_cpu=cpu, device=SimpleNamespace(max_compute_units=units))

    assert MIN_CPU_POPULATION == 4
    assert auto_population(device(True, 2), 7) == 4
    assert auto_population(device(True, 64), 7) == 9
    assert auto_population(device(False, 80), 7) == 32
