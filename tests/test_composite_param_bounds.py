"""Composite stages: every numeric parameter is bounded (issue 16).

An absurd value (1e308, 2**31 - 1, -1e308, nan, inf) is refused by the pipeline loader with
exit 2 and a message naming the parameter and the bound; the declared maximum itself runs in
bounded time on a tiny synthetic capture.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.cli import main
from difftex.errors import PipelineError
from difftex.pipeline import load_pipeline
from difftex.registry import default_registry
from difftex.stage import StageContext

pytestmark = pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning")

ROOT = Path(__file__).resolve().parents[1]
NON_FINITE = (".nan", ".inf", "-.inf")
#: seconds one stage run on the tiny capture may take with a parameter at its maximum (shared,
#: slow CI cores; a run at the defaults takes well under one)
TIME_LIMIT_S = 20.0


def composite_stages():
    registry = default_registry()
    return registry, sorted(
        (e.name, e.cls) for e in registry.entries() if e.name.startswith("compositor.")
    )


REGISTRY, STAGES = composite_stages()
NUMERIC = [
    (name, param) for name, cls in STAGES for param in cls.params if param.type in ("int", "float")
]


def pipeline_for(tmp_path, stage: str, params: dict | None = None):
    """pipelines/numpy.yaml with its compositor swapped for ``stage`` (and ``with: params``)."""
    doc = yaml.safe_load((ROOT / "pipelines" / "numpy.yaml").read_text())
    for entry in doc["stages"]:
        if entry["id"] == "composite":
            entry["use"] = stage
            if params:
                entry["with"] = params
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_every_numeric_parameter_declares_both_bounds():
    assert NUMERIC, "no composite stage found"
    for stage, param in NUMERIC:
        assert param.minimum is not None and param.maximum is not None, (stage, param.name)
        assert math.isfinite(param.minimum) and math.isfinite(param.maximum)


@pytest.mark.parametrize("stage,param", NUMERIC, ids=[f"{s}.{p.name}" for s, p in NUMERIC])
def test_absurd_values_are_refused_at_load_time(tmp_path, stage, param):
    path = pipeline_for(tmp_path, stage)
    # both spellings: the loader reads 1e308 as a float too (YAML 1.1 alone would give a string)
    floats = ["1.0e+308", "-1.0e+308", "1e308", "-1e308"]
    in_type = ["2147483647", "-2147483647"] + (floats if param.type == "float" else [])
    wrong_type = [] if param.type == "float" else floats
    non_finite = list(NON_FINITE) if param.type == "float" else []
    for text in in_type + wrong_type + non_finite:
        with pytest.raises(PipelineError) as info:
            load_pipeline(path, REGISTRY, [f"composite.{param.name}={text}"])
        message = str(info.value)
        assert f"composite.{param.name}" in message and "\n" not in message, message
        if text in in_type:
            bound = f">= {param.minimum}" if text.startswith("-") else f"<= {param.maximum}"
            assert bound in message, message
        elif text in wrong_type:
            assert "must be an integer" in message, message
        else:
            assert "finite" in message, message


@pytest.mark.parametrize("stage,param", NUMERIC, ids=[f"{s}.{p.name}" for s, p in NUMERIC])
def test_absurd_values_in_the_yaml_are_refused(tmp_path, stage, param):
    for value in (1.0e308, -1.0e308):
        path = pipeline_for(
            tmp_path,
            stage,
            {param.name: value if param.type == "float" else int(math.copysign(2147483647, value))},
        )
        with pytest.raises(PipelineError) as info:
            load_pipeline(path, REGISTRY)
        assert param.name in str(info.value)


@pytest.mark.parametrize(
    "override",
    [
        "composite.noise_scale=1.0e+308",
        "composite.glare_sigma_px=1.0e+308",
        "composite.glare_fine_sigma_px=1.0e+308",
        "composite.lean_sigma_px=1.0e+308",
        "composite.low_sigma_px=1.0e+308",
        "composite.memory_mb=1.0e+308",
        "composite.iterations=2147483647",
        "composite.k=.nan",
        "composite.memory_mb=.inf",
        "composite.noise_scale=1e308",
        "composite.memory_mb=1e308",
    ],
)
def test_reported_cases_exit_2_from_the_command_line(tmp_path, capsys, override):
    """The cases of issue 16 (exit 1 or a hang before): exit 2 before any capture is read.
    ``1e308`` as typed is a YAML string, refused as not a number."""
    path = pipeline_for(tmp_path, "compositor.robust_min", {"method": "window"})
    status = main(["run", str(path), "--set", override, "--out", str(tmp_path / "out")])
    assert status == 2
    err = capsys.readouterr().err.strip()
    assert override.split("=")[0] in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- the maxima run


def tiny_capture(root, frames=5, size=16):
    """``frames`` noisy 8-bit frames of a textured patch with a highlight in a different place
    in each, shifted by a pixel or two, with a sensor block (noise and vignetting)."""
    rng = np.random.default_rng(3)
    base = (0.1 + 0.3 * rng.random((size, size, 3))).astype(np.float32)
    ys, xs = np.mgrid[0:size, 0:size]
    (root / "frames").mkdir(parents=True)
    entries = []
    for k in range(frames):
        glare = 0.4 * np.exp(-((xs - 3 * k) ** 2 + (ys - 2 * k) ** 2) / 8.0)[..., None]
        linear = np.clip(base + glare + 0.01 * rng.standard_normal(base.shape), 0, 1)
        encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
        cv2.imwrite(str(root / "frames" / f"{k:04d}.png"), np.rint(encoded * 255).astype(np.uint8))
        entries.append({"image": f"frames/{k:04d}.png"})
    sensor = {
        "read_noise": 0.004,
        "shot_noise": 0.0004,
        "white_level": 1.0,
        "bit_depth": 8,
        "tone_curve": "srgb",
        "vignetting": 0.1,
    }
    doc = {"difftex_capture": 1, "reference": 0, "frames": entries, "metadata": {"sensor": sensor}}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc))
    return open_capture(root)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return tiny_capture(tmp_path_factory.mktemp("bounds") / "capture")


def run_stage(cls, capture, params: dict):
    n = len(capture.frames)
    homographies = {i: np.array([[1.0, 0, i % 2], [0, 1.0, -(i % 3)], [0, 0, 1]]) for i in range(n)}
    alignment = Alignment(homographies=homographies)
    scores = Scores(ncc={i: 1.0 for i in range(n)}, kept=list(range(n)))
    ctx = StageContext("composite", cls.defaults() | params, seed=0)
    start = time.perf_counter()
    out = cls().run(ctx, capture=capture, alignment=alignment, scores=scores)
    return out, time.perf_counter() - start


def maxima_cases():
    """(stage, params) runs: each numeric parameter at its maximum alone, under every method
    the stage has, and all of them at once."""
    cases = []
    for name, cls in STAGES:
        numeric = [p for p in cls.params if p.type in ("int", "float")]
        if not numeric:
            continue
        methods = next((p.choices for p in cls.params if p.name == "method"), (None,))
        for method in methods:
            base = {} if method is None else {"method": method}
            for p in numeric:
                cases.append((name, base | {p.name: p.maximum}))
            cases.append((name, base | {p.name: p.maximum for p in numeric}))
    return cases


MAXIMA = maxima_cases()


@pytest.mark.parametrize(
    "stage,params", MAXIMA, ids=[f"{s}-{'-'.join(f'{k}' for k in p)}"[:90] for s, p in MAXIMA]
)
def test_the_declared_maximum_runs_in_bounded_time(capture, stage, params):
    cls = dict(STAGES)[stage]
    params = (
        dict(params, exposure=True) if any(p.name == "exposure" for p in cls.params) else params
    )
    out, seconds = run_stage(cls, capture, params)
    assert seconds < TIME_LIMIT_S, (stage, params, seconds)
    diffuse = out["diffuse"].pixels
    assert diffuse.shape == (16, 16, 3) and np.isfinite(diffuse).all()
