"""The paper's claims, end to end on simulated captures with exact ground truth."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import difftex

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
SCENES = ("studio", "sun_clipped", "two_materials")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("stage-cache")


def run(pipeline: str, capture, out, cache_dir, *overrides):
    return difftex.run(
        PIPELINES / f"{pipeline}.yaml",
        capture=capture,
        out=out,
        overrides=list(overrides),
        cache_dir=cache_dir,
    )


@pytest.fixture(scope="module")
def suite(sim_capture_factory, cache_dir, tmp_path_factory):
    """metrics[scene][pipeline] for a small suite of scenes and the three reference pipelines."""
    out = tmp_path_factory.mktemp("runs")
    results = {}
    for scene in SCENES:
        capture = sim_capture_factory(scene)
        results[scene] = {
            p: run(p, capture, out / f"{scene}-{p}", cache_dir)
            for p in ("default", "baseline-median", "baseline-reference")
        }
    return results


@pytest.mark.parametrize("scene", SCENES)
def test_the_minimum_beats_median_and_reference_texture(suite, scene):
    m = {p: r["metrics"] for p, r in suite[scene].items()}
    assert m["default"]["texture_mse"] < m["baseline-median"]["texture_mse"]
    assert m["default"]["texture_mse"] < m["baseline-reference"]["texture_mse"]


@pytest.mark.parametrize("scene", SCENES)
def test_the_minimum_removes_highlights(suite, scene):
    """In the reference frame's highlights, the default's error is at least 5x below the
    reference frame's own."""
    m = suite[scene]["default"]["metrics"]
    assert m["highlight_pixels"] > 50
    assert m["highlight_residual"] * 5 <= m["highlight_residual_reference"]


@pytest.mark.opencl
def test_default_pipeline_numbers_on_the_studio_scene(suite):
    """Measured 6.4 / 4.7 / 0.40 at 320x240 with 13 frames; margins catch a broken stage."""
    m = suite["studio"]["default"]["metrics"]
    assert m["diffuse_mse"] < 12
    assert m["texture_mse_aligned"] < 9
    assert m["corner_error_px"] < 1.0
    report = suite["studio"]["default"]
    assert report["frames"]["used"][0] == 0 and len(report["frames"]["used"]) >= 3
    assert set(report["frames"]["dropped"]) | set(map(str, report["frames"]["used"])) == {
        str(i) for i in range(report["frames"]["total"])
    }
    from difftex import opencl

    ocl = opencl.get_context()  # the device the run's OpenCL stages chose, or none usable
    named = report["versions"]["opencl_device"]
    assert named == ocl.description if ocl is not None else named.startswith("none ("), named


def test_kernels_and_reference_implementations_agree(sim_capture, cache_dir, tmp_path):
    a = run("default", sim_capture, tmp_path / "a", cache_dir)["metrics"]
    b = run("numpy", sim_capture, tmp_path / "b", cache_dir)["metrics"]
    assert abs(a["diffuse_mse"] - b["diffuse_mse"]) < 0.2
    assert abs(a["corner_error_px"] - b["corner_error_px"]) < 0.5
    assert abs(a["texture_mse_aligned"] - b["texture_mse_aligned"]) < 1.0


def test_capture_without_orientation_runs_to_a_texture(sim_capture, cache_dir, tmp_path):
    capture = tmp_path / "no-imu"
    shutil.copytree(sim_capture, capture)
    doc = yaml.safe_load((capture / "capture.yaml").read_text())
    for frame in doc["frames"]:
        frame.pop("orientation", None)
    (capture / "capture.yaml").write_text(yaml.safe_dump(doc))
    report = run("default", capture, tmp_path / "out", cache_dir)
    assert (tmp_path / "out" / "texture.png").exists()
    assert report["metrics"]["corner_error_px"] < 3.0
    assert report["metrics"]["texture_mse_aligned"] < 15


def test_all_frames_rejected_is_exit_2_naming_the_threshold(sim_capture, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "difftex",
            "run",
            str(PIPELINES / "default.yaml"),
            "--capture",
            str(sim_capture),
            "--out",
            str(out),
            "--set",
            "score.threshold=0.9999",
            "--no-cache",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2, proc.stderr
    error = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(error) == 1 and "score.threshold" in error[0] and "capture.yaml" in error[0]
    assert not (out / "report.json").exists()


def test_report_records_why_each_frame_was_dropped(suite):
    report = suite["sun_clipped"]["default"]
    reasons = report["frames"]["dropped"].values()
    assert all(isinstance(r, str) and r for r in reasons)
    ncc = report["frames"]["ncc"]
    assert all(-1.0 <= v <= 1.0 for v in ncc.values())
    stages = {s["id"]: s for s in report["stages"]}
    assert stages["align"]["record"] and stages["fit"]["record"]
    assert json.dumps(report)  # JSON-able throughout
