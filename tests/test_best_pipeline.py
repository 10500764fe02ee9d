"""pipelines/best.yaml against the paper's default.yaml, end to end on small simulated captures
(320 x 240, 13 frames). Measured figures are in docs/best.md; the margins here catch a broken
stage, not a noisy run."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import difftex

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
CHECKER = {"material.albedo.generator": "checker", "material.albedo.scale_m": 0.02}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("best-cache")


def run(name, capture, out, cache_dir, *overrides):
    return difftex.run(
        PIPELINES / f"{name}.yaml",
        capture=capture,
        out=out,
        overrides=list(overrides),
        cache_dir=cache_dir,
    )


@pytest.fixture(scope="module")
def studio(sim_capture, cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("best-runs")
    return {name: run(name, sim_capture, out / name, cache_dir) for name in ("best", "default")}


def stage_record(report, stage_id):
    return next(s["record"] for s in report["stages"] if s["id"] == stage_id)


def test_best_beats_default_on_studio(studio):
    """Measured: diffuse_mse 3.5 vs 7.5, corner_error_px 0.21 vs 0.67."""
    best, default = studio["best"]["metrics"], studio["default"]["metrics"]
    assert best["diffuse_mse"] < 0.75 * default["diffuse_mse"]
    assert best["texture_mse_aligned"] < default["texture_mse_aligned"]
    assert best["corner_error_px"] <= 0.5
    assert best["highlight_residual"] < default["highlight_residual"]


def test_confidence_written_and_reported(studio):
    report = studio["best"]
    image = cv2.imread(str(Path(report["out"]) / "confidence.png"), cv2.IMREAD_UNCHANGED)
    assert image is not None and image.dtype == np.uint8
    record = stage_record(report, "composite")
    assert 0.3 < record["confidence_mean"] <= 1.0
    assert 0.0 <= record["unconfirmed_fraction"] < 0.05
    x0, y0, x1, y1 = record["region"]["window"]  # region: sample: assessed in the box only
    assert record["region"]["fraction"] < 0.8
    assert abs(image[y0:y1, x0:x1].mean() / 255.0 - record["confidence_mean"]) < 0.05


def test_residual_misalignment_in_the_report(studio):
    record = stage_record(studio["best"], "refine")
    assert record["residual_px_median"] is not None and record["residual_px_median"] < 0.4
    used = studio["best"]["frames"]["used"]
    assert len(used) > len(studio["default"]["frames"]["used"])


def test_sub_pixel_corners(studio, sim_capture, cache_dir, tmp_path):
    """The fitter's edge refinement is what brings the corners under half a pixel: without it
    the annealed rectangle's corners are about a pixel off."""
    plain = run("best", sim_capture, tmp_path / "no-refine", cache_dir, "fit.refine=false")
    assert studio["best"]["metrics"]["corner_error_px"] <= 0.5
    assert plain["metrics"]["corner_error_px"] > 1.5 * studio["best"]["metrics"]["corner_error_px"]


def test_repetitive_checker(sim_capture_factory, cache_dir, tmp_path):
    """A checker (2 cm cells): SIFT + RANSAC mostly fails or locks a period off, and the
    minimum keeps the seams; the IMU-guided matcher, ECC refinement and robust envelope bring
    it far lower. The scorer's glare mask already drops most of default's misaligned frames
    (default 95 -> 23, docs/plugins.md), so best.yaml is held to half of default and to an
    absolute bound just above what it measured before (11) and measures now (9.1)."""
    capture = sim_capture_factory("studio", sets=CHECKER)
    best = run("best", capture, tmp_path / "best", cache_dir)["metrics"]
    default = run("default", capture, tmp_path / "default", cache_dir)["metrics"]
    assert best["diffuse_mse"] < default["diffuse_mse"] / 2
    assert best["diffuse_mse"] < 12
    assert best["corner_error_px"] <= 0.5


def test_texture_reprojected_from_the_flat_diffuse():
    """diffuse.png keeps the reference's vignetting (as diffuse_reference), texture.png must be
    flat (as diffuse_texture): best.yaml reprojects the compositor's diffuse_flat."""
    from difftex.pipeline import load_pipeline

    pipeline = load_pipeline(PIPELINES / "best.yaml")
    stages = {spec.id: spec for spec in pipeline.stages}
    assert stages["reproject"].inputs["diffuse"] == ("composite", "diffuse_flat")
    assert stages["segment"].inputs["diffuse"] == ("composite", "diffuse")
