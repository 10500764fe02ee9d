"""``difftex run --corners`` (issue 17): the pipeline's segment and fit stages replaced by
``fitter.manual`` (difftex.pipeline.use_corners), the flag's errors (exit 2, one line), and the
same texture as the fitted quad's when given its corners."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import difftex
from difftex.artifacts import Image, Quad
from difftex.capture import open_capture
from difftex.cli import main
from difftex.errors import PipelineError, StageError
from difftex.pipeline import load_pipeline, parse_corners
from difftex.plugins.fit.manual import ManualFitter, check_corners
from difftex.plugins.reproject.warp import WarpReprojector
from difftex.stage import StageContext

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
SQUARE = "10,20,110,20,110,120,10,120"


def test_the_transform_finds_the_fitter_and_drops_the_segmenter():
    pipe = load_pipeline(PIPELINES / "default.yaml", corners=SQUARE)
    assert [(s.id, s.use) for s in pipe.order()] == [
        ("select", "selector.hemisphere"),
        ("align", "matcher.sift"),
        ("score", "scorer.ncc"),
        ("composite", "compositor.min_opencl"),
        ("fit", "fitter.manual"),
        ("reproject", "reprojector.opencl"),
    ]
    fit = pipe.stage("fit")
    assert fit.params["corners"] == [10.0, 20.0, 110.0, 20.0, 110.0, 120.0, 10.0, 120.0]
    assert fit.inputs == {"capture": ("capture", "capture"), "diffuse": ("composite", "diffuse")}
    assert pipe.stage("reproject").inputs["quad"] == ("fit", "quad")
    # --set reaches the manual fitter (the overrides come after the transform)
    pipe = load_pipeline(PIPELINES / "wall.yaml", overrides=["fit.aspect=2.0"], corners=SQUARE)
    assert pipe.stage("fit").params["aspect"] == 2.0
    assert "segment" not in [s.id for s in pipe.stages]


def test_explicit_wiring_is_kept(tmp_path):
    pipe = tmp_path / "p.yaml"
    pipe.write_text("""difftex_pipeline: 1
stages:
  - {id: a, use: selector.all}
  - {id: b, use: matcher.sift}
  - {id: c, use: scorer.ncc}
  - {id: d1, use: compositor.min}
  - {id: d2, use: compositor.median}
  - {id: s, use: segmenter.floodfill, inputs: {diffuse: d1}}
  - {id: f, use: fitter.annealing, inputs: {diffuse: d1, mask: s}}
  - {id: r, use: reprojector.warp, inputs: {quad: f.quad}}
""")
    spec = load_pipeline(pipe, corners=[0, 0, 50, 0, 50, 40, 0, 40])
    assert [s.id for s in spec.stages] == ["a", "b", "c", "d1", "d2", "f", "r"]
    assert spec.stage("f").inputs["diffuse"] == ("d1", "diffuse")
    assert spec.stage("r").inputs == {
        "capture": ("capture", "capture"),
        "diffuse": ("d2", "diffuse"),
        "quad": ("f", "quad"),
    }


def test_parse_corners_forms(tmp_path):
    want = [1.0, 2.0, 3.0, 2.0, 3.0, 4.0, 1.0, 4.0]
    assert parse_corners("1,2,3,2,3,4,1,4") == want
    assert parse_corners(" 1, 2 ,3,2,3,4,1,4 ") == want
    (tmp_path / "c.yaml").write_text("corners: [[1, 2], [3, 2], [3, 4], [1, 4]]\n")
    assert parse_corners(str(tmp_path / "c.yaml")) == want
    (tmp_path / "c.json").write_text(json.dumps(want))
    assert parse_corners(tmp_path / "c.json") == want
    with pytest.raises(PipelineError, match="--corners"):
        parse_corners("1,2,3")
    with pytest.raises(PipelineError, match="no 'corners' key"):
        (tmp_path / "d.yaml").write_text("points: [1, 2]\n")
        parse_corners(str(tmp_path / "d.yaml"))
    with pytest.raises(PipelineError, match="8 numbers"):
        (tmp_path / "e.yaml").write_text("corners: [[1, 2], [3, 2, 5], [3, 4], [1, 4]]\n")
        parse_corners(str(tmp_path / "e.yaml"))


def test_quad_geometry_checks():
    assert check_corners([0, 0, 10, 0, 10, 5, 0, 5]).shape == (4, 2)
    for bad, what in (
        ([0, 0, 0, 5, 10, 5, 10, 0], "counter-clockwise"),
        ([0, 0, 10, 5, 10, 0, 0, 5], "convex"),
        ([0, 0, 10, 0, 20, 0, 0, 10], "convex"),
        ([0, 0, 10, 0, 4, 2, 10, 10], "convex"),
        ([0, 0, 0.5, 0, 0.5, 0.5, 0, 0.5], "degenerate"),
        ([0, 0, 2e6, 0, 2e6, 10, 0, 10], "finite"),
        ([0, 0, 10, 0, 10, 10], "8 numbers"),
    ):
        with pytest.raises(Exception, match=what):
            check_corners(bad)


@pytest.mark.parametrize(
    "value, message",
    [
        ("1,2,3", "8 numbers"),
        ("a,b,c,d,e,f,g,h", "comma-separated"),
        ("0,0,0,10,10,10,10,0", "counter-clockwise"),
        ("0,0,10,10,10,0,0,10", "convex"),
        ("nan,0,10,0,10,10,0,10", "finite"),
        ("missing.yaml", "file not found"),
    ],
)
def test_bad_corners_exit_2_with_one_line(value, message, tmp_path, capsys):
    code = main(
        [
            "run",
            str(PIPELINES / "numpy.yaml"),
            "--capture",
            str(tmp_path),
            "--out",
            str(tmp_path / "out"),
            f"--corners={value}",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("difftex: error:") and message in err[0], err
    assert "--corners" in err[0]
    assert not (tmp_path / "out").exists()


def test_a_pipeline_without_fitter_is_refused(tmp_path):
    pipe = tmp_path / "p.yaml"
    pipe.write_text("difftex_pipeline: 1\nstages:\n  - {use: selector.all}\n")
    with pytest.raises(PipelineError, match="outputs a quad"):
        load_pipeline(pipe, corners=SQUARE)


@pytest.fixture(scope="module")
def fitted(sim_capture, tmp_path_factory):
    """The numpy pipeline's run on the studio capture (its corners and texture)."""
    out = tmp_path_factory.mktemp("fitted") / "run"
    report = difftex.run(PIPELINES / "numpy.yaml", capture=sim_capture, out=out, use_cache=False)
    return report, out


def test_corners_of_the_fitted_quad_give_its_texture(fitted, sim_capture, tmp_path):
    """--corners from the fitted run's report.json: the same texture (the report rounds the
    corners to 1e-4 px, so within a level, not bytes)."""
    report, out = fitted
    code = main(
        [
            "run",
            str(PIPELINES / "numpy.yaml"),
            "--capture",
            str(sim_capture),
            "--out",
            str(tmp_path / "manual"),
            "--corners",
            str(out / "report.json"),
        ]
    )
    assert code == 0
    manual = json.loads((tmp_path / "manual" / "report.json").read_text())
    assert [s["plugin"] for s in manual["stages"]][-2:] == ["fitter.manual", "reprojector.warp"]
    assert manual["texture_size"] == report["texture_size"]
    np.testing.assert_allclose(manual["corners"], report["corners"], atol=1e-4)
    a = cv2.imread(str(out / "texture.png")).astype(int)
    b = cv2.imread(str(tmp_path / "manual" / "texture.png")).astype(int)
    assert np.abs(a - b).max() <= 1 and np.mean(a != b) < 0.01
    assert manual["metrics"]["corner_error_px"] == pytest.approx(
        report["metrics"]["corner_error_px"], abs=1e-3
    )


def test_exact_corners_give_the_same_bytes(fitted, sim_capture):
    """Stage level, unrounded: the manual quad of the fitter's corners is the same quad (same
    aspect through the same orientation), so the reprojector writes the same texture."""
    capture = open_capture(sim_capture)
    report, out = fitted
    fit = next(s for s in report["stages"] if s["id"] == "fit")
    corners = np.asarray(fit["record"]["corners"], dtype=np.float64)
    diffuse = Image(pixels=np.asarray(cv2.imread(str(out / "diffuse.png")), np.float32) / 255.0)
    ctx = StageContext("fit", ManualFitter.defaults() | {"corners": corners.ravel().tolist()})
    quad = ManualFitter().run(ctx, capture, diffuse)["quad"]
    assert quad.aspect == pytest.approx(fit["record"]["aspect"], rel=1e-12)
    fitted_quad = Quad(corners=corners, aspect=fit["record"]["aspect"])
    r = WarpReprojector()
    one = r.run(StageContext("r", r.defaults()), capture, diffuse, quad)["texture"].pixels
    two = r.run(StageContext("r", r.defaults()), capture, diffuse, fitted_quad)["texture"].pixels
    assert np.array_equal(one, two)


def test_corners_far_outside_the_image_are_a_stage_error(sim_capture):
    capture = open_capture(sim_capture)
    diffuse = Image(pixels=np.zeros((capture.height, capture.width, 3), np.float32))
    ctx = StageContext(
        "fit", ManualFitter.defaults() | {"corners": [0, 0, 5000, 0, 5000, 100, 0, 100]}
    )
    with pytest.raises(StageError, match="image sizes outside"):
        ManualFitter().run(ctx, capture, diffuse)
    with pytest.raises(StageError, match="no corners"):
        ManualFitter().run(StageContext("fit", ManualFitter.defaults()), capture, diffuse)
