"""Alignment stages: every numeric parameter is bounded (issue 16).

An absurd value (1e308, -1e308, 2**31 - 1, -2**31, 10**400) is refused by the pipeline loader
with exit 2 and one line naming the parameter; each declared maximum itself finishes in bounded
time and memory on a small synthetic image, so the bound is one the stage can honour.
"""

from __future__ import annotations

import math
import resource
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.cli import main
from difftex.errors import PipelineError
from difftex.pipeline import load_pipeline
from difftex.plugins.align.ecc import (
    EccConfig,
    EccRefiner,
    refine_ecc_pyramid,
    residual_misalignment,
)
from difftex.plugins.align.features import ESTIMATORS, MatchConfig, _robust_homography
from difftex.plugins.align.guided import GuidedSiftMatcher, register_by_correlation
from difftex.plugins.align.matcher import map_frames, match_pair
from difftex.registry import default_registry

ROOT = Path(__file__).resolve().parents[1]
#: seconds one call at a maximum may take on the small image (shared, slow CI cores; at the
#: defaults each takes well under one)
TIME_LIMIT_S = 20.0
#: growth of the process's peak resident memory one call at a maximum may cause
MEMORY_LIMIT_MB = 1024
#: the stage of each alignment family, the pipeline that uses it and the stage id there
PIPELINES = {
    "matcher.sift": ("default.yaml", "align"),
    "matcher.orb": ("fast.yaml", "align"),
    "matcher.akaze": ("default.yaml", "align"),
    "matcher.guided": ("best.yaml", "align"),
    "aligner.refine_ecc": ("best.yaml", "refine"),
}
ABSURD = (
    "1.0e+308",
    "-1.0e+308",
    "1e308",
    "2147483647",
    "-2147483648",
    "1" + "0" * 400,
    "-1" + "0" * 400,
    ".nan",
    ".inf",
)

REGISTRY = default_registry()
STAGES = {name: REGISTRY.get(name) for name in PIPELINES}
NUMERIC = [
    (name, param)
    for name, cls in STAGES.items()
    for param in cls.params
    if param.type in ("int", "float")
]


def pipeline_for(tmp_path, stage: str) -> tuple[Path, str]:
    """A pipeline that runs ``stage`` (a copy of the one in PIPELINES, its ``use:`` swapped
    where needed) and the stage's id there."""
    name, stage_id = PIPELINES[stage]
    doc = yaml.safe_load((ROOT / "pipelines" / name).read_text())
    for entry in doc["stages"]:
        if entry["id"] == stage_id:
            entry["use"] = stage
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, stage_id


def test_every_numeric_parameter_declares_both_bounds():
    assert len(STAGES) == 5 and NUMERIC
    for stage, param in NUMERIC:
        assert param.minimum is not None and param.maximum is not None, (stage, param.name)
        assert math.isfinite(param.minimum) and math.isfinite(param.maximum)
        assert (
            param.minimum <= param.default <= param.maximum if param.default is not None else True
        ), (stage, param.name)


@pytest.mark.parametrize("stage,param", NUMERIC, ids=[f"{s}.{p.name}" for s, p in NUMERIC])
def test_absurd_values_are_refused_at_load_time(tmp_path, stage, param):
    path, stage_id = pipeline_for(tmp_path, stage)
    for text in ABSURD:
        with pytest.raises(PipelineError) as info:
            load_pipeline(path, REGISTRY, [f"{stage_id}.{param.name}={text}"])
        message = str(info.value)
        assert f"{stage_id}.{param.name}" in message and "\n" not in message, (text, message)


@pytest.mark.parametrize(
    "override",
    [
        "align.max_scale=1.0e+308",
        "align.max_scale=1e308",
        "align.ratio=" + "9" * 400,
        "refine.max_scale=1.0e+308",
        "refine.hp_sigma=1.0e+308",
        "refine.iterations=2147483647",
        "refine.levels=2147483647",
        "align.guide_working_size=2147483647",
        "align.max_iters=2147483647",
        "align.flow_levels=2147483647",
    ],
)
def test_reported_cases_exit_2_from_the_command_line(tmp_path, capsys, override):
    """The cases of issue 16 (exit 1 or a hang before): exit 2 before any capture is read."""
    status = main(
        [
            "run",
            str(ROOT / "pipelines" / "best.yaml"),
            "--capture",
            str(tmp_path / "missing"),
            "--set",
            override,
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert status == 2
    err = capsys.readouterr().err.strip()
    assert override.split("=")[0] in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- the maxima run


def texture(size=(200, 150), seed=1) -> np.ndarray:
    """A small procedural material (BGR float in [0, 1]): blurred noise at three scales."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        noise = rng.random((h, w)).astype(np.float32)
        img += (cv2.GaussianBlur(noise, (0, 0), sigma) - 0.5) * sigma**0.5
    grey = np.clip(0.5 + img, 0, 1)
    return np.repeat(grey[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def pair():
    """(frame, reference, true H frame -> reference) of the small texture."""
    tex = texture((260, 200))
    A_ref = np.array([[1.0, 0, -30], [0, 1.0, -25], [0, 0, 1]])
    A_frame = np.array([[0.98, 0.04, -28], [-0.03, 1.01, -20], [2e-5, -1e-5, 1]])
    reference = cv2.warpPerspective(tex, A_ref, (200, 150), borderMode=cv2.BORDER_REFLECT)
    frame = cv2.warpPerspective(tex, A_frame, (200, 150), borderMode=cv2.BORDER_REFLECT)
    return frame, reference, A_ref @ np.linalg.inv(A_frame)


def bounded(call):
    """Run ``call``; assert it took at most TIME_LIMIT_S and MEMORY_LIMIT_MB more peak memory."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    call()
    seconds = time.perf_counter() - start
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak) / 1024
    assert seconds < TIME_LIMIT_S and grown_mb < MEMORY_LIMIT_MB, (seconds, grown_mb)


MATCHER_MAXIMA = [
    (method, param)
    for method in ("sift", "orb", "akaze")
    for param in STAGES[f"matcher.{method}"].params
    if param.type in ("int", "float")
]


@pytest.mark.parametrize(
    "method,param", MATCHER_MAXIMA, ids=[f"{m}.{p.name}" for m, p in MATCHER_MAXIMA]
)
def test_matcher_maximum_runs_in_bounded_time(pair, method, param):
    frame, reference, _ = pair
    if param.name == "threads":
        bounded(lambda: list(map_frames(lambda i: i, list(range(8)), int(param.maximum))))
        return
    value = int(param.maximum) if param.type == "int" else param.maximum
    bounded(lambda: match_pair(frame, reference, method, **{param.name: value}))


@pytest.mark.parametrize("estimator", sorted(ESTIMATORS))
def test_robust_estimator_at_its_maxima_on_outliers(estimator):
    """max_iters and confidence at their maxima on matches with no consensus at all (every
    iteration runs): the estimators stop within the limit."""
    p = STAGES["matcher.sift"].defaults()
    params = {param.name: param for param in STAGES["matcher.sift"].params}
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 200, (400, 2)).astype(np.float32)
    dst = rng.uniform(0, 200, (400, 2)).astype(np.float32)
    config = MatchConfig(
        estimator=estimator,
        ransac_threshold=p["ransac_threshold"],
        max_iters=int(params["max_iters"].maximum),
        confidence=params["confidence"].maximum,
    )
    bounded(lambda: _robust_homography(src, dst, config))


def test_orb_at_its_largest_pyramid_on_a_small_image(pair):
    frame, reference, _ = pair
    levels = STAGES["matcher.orb"].params
    maximum = int(next(p for p in levels if p.name == "levels").maximum)
    bounded(lambda: match_pair(frame, reference, "orb", levels=maximum, max_features=None))


ECC_MAXIMA = [param for param in EccRefiner.params if param.type in ("int", "float")]


@pytest.mark.parametrize("param", ECC_MAXIMA, ids=[p.name for p in ECC_MAXIMA])
def test_ecc_maximum_runs_in_bounded_time(pair, param):
    frame, reference, true = pair
    config = EccConfig.from_params(EccRefiner.defaults())
    value = int(param.maximum) if param.type == "int" else param.maximum
    if param.name == "iterations":
        kwargs = dict(iterations=value, eps=0.0)  # eps 0: every iteration runs
    elif param.name in ("levels", "eps", "hp_sigma"):
        kwargs = {param.name: value}
    else:
        kwargs = {}  # thresholds: they do not change the work
    settings = (
        dict(
            levels=config.levels,
            iterations=config.iterations,
            eps=config.eps,
            hp_sigma=config.hp_sigma,
        )
        | kwargs
    )

    def refine():
        try:
            H, _ = refine_ecc_pyramid(frame, reference, true, None, **settings)
        except Exception as exc:  # a refusal is fine, a hang or a crash is not
            assert type(exc).__name__ == "EccFailure", exc
            H = true
        residual_misalignment(frame, reference, H)

    bounded(refine)


def test_guided_maxima_run_in_bounded_time(pair):
    frame, reference, true = pair
    params = {p.name: p for p in GuidedSiftMatcher.params}
    size = int(params["guide_working_size"].maximum)
    bounded(lambda: register_by_correlation(frame, reference, true, working_size=size))
    # the correlation search at that size on a frame that large (it never enlarges)
    big = cv2.resize(reference, (size, size * 3 // 4), interpolation=cv2.INTER_LINEAR)
    bounded(lambda: register_by_correlation(big, big, np.eye(3), scales=[1.0], working_size=size))
