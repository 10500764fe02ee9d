"""Selector, scorer, segmenter, fitter and reprojector stages: every numeric parameter is
bounded (issue 16).

An absurd value is refused by the pipeline loader (exit 2, naming the parameter), products of
parameters that multiply the work (restarts x iterations, width x height) are refused by the
stages' ``check_params`` at load time, and the declared maxima themselves finish in bounded time
on small synthetic inputs, so the bounds are honest.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from difftex.cli import main
from difftex.errors import PipelineError, StageError
from difftex.pipeline import load_pipeline
from difftex.plugins.fit.annealing import Schedule, anneal_chain, initial_states
from difftex.plugins.fit.annealing_opencl import MAX_CHAIN_STEPS
from difftex.plugins.fit.edges import refine_corners
from difftex.plugins.fit.rectangle import RectangleProblem
from difftex.plugins.fit.stage import MAX_SEARCH_PX, MAX_STEPS, rectangle_problem
from difftex.plugins.reproject.warp import MAX_SIDE, MAX_TEXELS, reproject, texture_coverage
from difftex.plugins.segment.floodfill import MAX_RADIUS, SegmentationError, segment_floodfill
from difftex.registry import default_registry

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = str(ROOT / "pipelines" / "default.yaml")
#: stage id in default.yaml of each of these stage families (fitter/reprojector: the OpenCL
#: stages; their reference twins declare the same parameters)
STAGE_IDS = {
    "selector.hemisphere": "select",
    "scorer.ncc": "score",
    "segmenter.floodfill": "segment",
    "fitter.annealing_opencl": "fit",
    "reprojector.opencl": "reproject",
}
ABSURD = ("1e308", "-1e308", "2147483647", "-2147483648", str(10**400))
#: seconds a function may take at a declared maximum (shared, slow CI cores)
TIME_LIMIT_S = 30.0

REGISTRY = default_registry()
FAMILIES = ("selector.", "scorer.", "segmenter.", "fitter.", "reprojector.")
NUMERIC = [
    (e.name, p)
    for e in REGISTRY.entries()
    if e.name.startswith(FAMILIES)
    for p in e.cls.params
    if p.type in ("int", "float")
]


def test_every_numeric_parameter_is_bounded():
    assert NUMERIC
    unbounded = [
        f"{name}.{p.name}"
        for name, p in NUMERIC
        if p.choices is None and (p.minimum is None or p.maximum is None)
    ]
    assert unbounded == []


@pytest.mark.parametrize(
    "stage,param",
    [(n, p) for n, p in NUMERIC if n in STAGE_IDS],
    ids=lambda v: getattr(v, "name", v),
)
def test_absurd_values_are_refused_at_load(stage, param):
    key = f"{STAGE_IDS[stage]}.{param.name}"
    for value in ABSURD:
        with pytest.raises(PipelineError) as err:
            load_pipeline(DEFAULT, overrides=[f"{key}={value}"])
        assert key in str(err.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ["segment.noise_floor=1e308"],
        ["segment.open_radius=2147483647"],
        ["segment.close_radius=2147483647"],
        ["segment.open_radius=5000"],
        ["fit.refine_search_px=1e308"],
        ["fit.refine_search_px=100000"],
        ["fit.restarts=1000", "fit.iterations=1000000"],
        ["fit.restarts=1000", "fit.iterations=21"],
        ["fit.restarts=100", "fit.population=4096", "fit.iterations=200"],
        ["reproject.width=32768"],
        ["reproject.width=1", "reproject.height=32768"],
        ["reproject.width=8192"],
        ["reproject.width=4096", "reproject.height=4097"],
    ],
    ids=lambda v: " ".join(v),
)
def test_reported_cases_exit_2_at_load(overrides, capsys, tmp_path):
    args = ["run", DEFAULT, "--out", str(tmp_path / "out")]
    for text in overrides:
        args += ["--set", text]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and overrides[-1].split("=")[0].split(".")[0] in err[0]
    assert not (tmp_path / "out").exists()


def test_products_at_their_maxima_load():
    load_pipeline(DEFAULT, overrides=["fit.restarts=100", f"fit.iterations={MAX_STEPS // 100}"])
    load_pipeline(
        DEFAULT,
        overrides=[f"reproject.width={MAX_SIDE}", f"reproject.height={MAX_TEXELS // MAX_SIDE}"],
    )
    load_pipeline(
        DEFAULT,
        overrides=[
            "fit.restarts=1",
            "fit.population=4096",
            f"fit.iterations={MAX_CHAIN_STEPS // 4096}",
        ],
    )


def _timed(fn, *args, allowed=(), **kwargs):
    """``fn(*args, **kwargs)`` within TIME_LIMIT_S; an ``allowed`` exception (a message about
    the input, not a crash) counts as finishing."""
    start = time.perf_counter()
    try:
        result = fn(*args, **kwargs)
    except allowed:
        result = None
    assert time.perf_counter() - start < TIME_LIMIT_S
    return result


def _plate(size=96):
    """A grey plate on a darker table, BGR float."""
    image = np.full((size, size, 3), 0.25, np.float32)
    image[size // 4 : 3 * size // 4, size // 5 : 4 * size // 5] = (0.7, 0.6, 0.5)
    return image


def test_segmenter_maxima_finish():
    image = _plate()
    # at extreme values no sample may be left: a SegmentationError (exit 2), not a hang
    for options in (
        {"noise_floor": 100.0},
        {"outlier_sigma": 100.0},
        {"tolerance": 1000.0},
        {"open_radius": MAX_RADIUS},
        {"close_radius": MAX_RADIUS},
        {"refine_passes": 100, "shading_sigma": 4096.0},
        {"border_width": 4096.0},
        {"sample_tolerance": 1000.0, "open_radius": MAX_RADIUS},
    ):
        _timed(segment_floodfill, image, allowed=SegmentationError, **options)


def _problem():
    mask = np.zeros((60, 80), bool)
    mask[10:50, 15:65] = True
    K = np.array([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]])
    return RectangleProblem.create(mask, K, None)


@pytest.mark.slow
def test_fitter_maxima_finish():
    problem = _problem()
    rng = np.random.default_rng(0)
    start = initial_states(problem, 1, rng)[0]
    _timed(anneal_chain, problem, start, Schedule(MAX_STEPS, 1.0, 1.0, 1.0, 1.0), rng)
    image = np.where(problem.mask[..., None], 0.8, 0.2).astype(np.float32).repeat(3, axis=2)
    corners = np.array([[15.5, 10.5], [64.5, 10.5], [64.5, 49.5], [15.5, 49.5]])
    _timed(refine_corners, image, problem.mask, corners, MAX_SEARCH_PX)


def test_singular_projection_is_a_stage_error(tmp_path):
    class Capture:
        yaml_path = tmp_path / "capture.yaml"

    K = np.array([[80.0, 0, 1e308], [0, 80.0, 30], [0, 0, 1]])
    with pytest.raises(StageError, match="intrinsics"):
        rectangle_problem("fit", Capture(), np.ones((8, 8), bool), K, None)


def test_reprojector_maxima_finish():
    image = _plate(64)
    corners = np.array([[10.0, 12.0], [54.0, 12.0], [54.0, 50.0], [10.0, 50.0]])
    for size in ((MAX_SIDE, 1), (1, MAX_SIDE), (MAX_SIDE, 64)):
        texture = _timed(reproject, image, corners, size, "lanczos", 32)
        assert texture.shape[:2] == size[::-1]
        assert _timed(texture_coverage, image.shape, corners, size).shape == size[::-1]
