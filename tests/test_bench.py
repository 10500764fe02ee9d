"""difftex bench: suite validation, comparison, tables, and the quick suite end to end (serial
and on a two-worker Dask cluster, which must give identical results)."""

from __future__ import annotations

import argparse
import base64
import copy
import csv
import json
import os
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from difftex.bench.compare import compare_results, format_comparison
from difftex.bench.results import COMPARABLE_FIELDS, check_row, comparable, load_results
from difftex.bench.suite import SuiteError, load_suite
from difftex.errors import DifftexError, OutputError, PluginError

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "suites" / "quick.yaml"
ADAPTER = "difftex.simulator.bench_adapter:capture_for_scene"
HEADER = "difftex_suite: 1\n"


def write_suite(tmp_path: Path, body: str, name: str = "suite.yaml") -> Path:
    path = tmp_path / name
    path.write_text(HEADER + body.replace("ROOT", str(ROOT)))
    return path


# --------------------------------------------------------------------------- suite files


def test_every_shipped_suite_loads():
    quick = load_suite(QUICK)
    assert [i.name for i in quick.inputs] == ["studio", "two_materials"]
    assert [p.name for p in quick.pipelines] == ["default", "numpy", "baseline-median"]
    assert [c.id for c in quick.combinations()][:2] == ["studio__default", "studio__numpy"]
    standard = load_suite(ROOT / "suites" / "standard.yaml")
    scenes = sorted(p.stem for p in (ROOT / "scenes").glob("*.yaml"))
    assert sorted(i.name for i in standard.inputs) == scenes
    assert standard.pipelines[0].name == "default"  # listed first, not repeated
    assert len({p.name for p in standard.pipelines}) == len(standard.pipelines)
    files = {p.stem for p in (ROOT / "pipelines").glob("*.yaml")}
    assert files <= {p.name for p in standard.pipelines}
    scaling = load_suite(ROOT / "suites" / "scaling.yaml")
    assert scaling.frames == [5, 10, 20, 30, 40, 50, 100]
    assert scaling.inputs[0].sets["trajectory.frames"] >= 99


def test_frames_and_sets_become_overrides(tmp_path):
    path = write_suite(
        tmp_path,
        """
scene_set: {camera.width: 320}
scenes:
  - scene: ROOT/scenes/studio.yaml
    set: {trajectory.frames: 8}
pipelines:
  - pipeline: ROOT/pipelines/numpy.yaml
    set: {score.threshold: 0.8, select.sampling: stratified}
frames: [5, 10]
""",
    )
    suite = load_suite(path)
    combos = suite.combinations()
    assert [c.id for c in combos] == [
        "studio__numpy_score.threshold_0.8_select.sampling_stratified__n005",
        "studio__numpy_score.threshold_0.8_select.sampling_stratified__n010",
    ]
    assert combos[0].overrides == [
        "score.threshold=0.8",
        "select.sampling=stratified",
        "select.count=5",
    ]
    assert combos[0].input.sets == {"camera.width": 320, "trajectory.frames": 8}
    assert combos[1].pipeline.name == "numpy[score.threshold=0.8,select.sampling=stratified]"


BAD_SUITES = [
    ("pipelnes: []\n", 2, "unknown key 'pipelnes'"),
    ("scenes: [ROOT/scenes/studio.yaml]\n", None, "missing required key 'pipelines'"),
    ("scenes: [ROOT/scenes/nope.yaml]\npipelines: [ROOT/pipelines/numpy.yaml]\n", 2, "not found"),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines:\n  - pipeline: ROOT/pipelines/numpy.yaml\n"
        "    set: {select.cont: 3}\n",
        5,
        "no parameter 'cont'",
    ),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines: [ROOT/pipelines/numpy.yaml]\n"
        "frames: [5, 0]\n",
        4,
        "frames[1] must be >= 1",
    ),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines: [ROOT/pipelines/numpy.yaml]\n"
        "frames: [5]\nframes_param: pick.count\n",
        4,
        "no stage with id 'pick'",
    ),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines:\n  - ROOT/pipelines/numpy.yaml\n"
        "  - ROOT/pipelines/numpy.yaml\n",
        5,
        "pipeline name 'numpy' is used twice",
    ),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines: [ROOT/pipelines/numpy.yaml]\n"
        "expect:\n  - max: {texture_mse_alinged: 3}\n",
        5,
        "unknown metric",
    ),
    (
        "scenes: [ROOT/scenes/studio.yaml]\npipelines: [ROOT/pipelines/numpy.yaml]\n"
        "expect:\n  - pipeline: [numpy, nope]\n    max: {diffuse_mse: 3}\n",
        5,
        "one of numpy",
    ),
    (
        "captures: [ROOT/scenes]\npipelines: [ROOT/pipelines/numpy.yaml]\n",
        2,
        "not a capture directory",
    ),
]


@pytest.mark.parametrize("body,line,fragment", BAD_SUITES)
def test_suite_errors_name_file_and_line(tmp_path, body, line, fragment):
    path = write_suite(tmp_path, body)
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    text = str(err.value)
    assert fragment in text
    assert text.startswith(str(path))
    if line is not None:
        assert err.value.line == line, text


def test_a_broken_pipeline_file_reports_its_own_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        (ROOT / "pipelines" / "numpy.yaml").read_text().replace("compositor.min", "compositor.minn")
    )
    path = write_suite(tmp_path, f"scenes: [ROOT/scenes/studio.yaml]\npipelines: [{bad}]\n")
    with pytest.raises(DifftexError) as err:
        load_suite(path)
    assert err.value.path == str(bad) and "compositor.minn" in str(err.value)


# --------------------------------------------------------------------------- comparison


def _results(rows: list[dict]) -> dict:
    full = []
    for r in rows:
        full.append(
            {
                "scene": r.get("scene", "s"),
                "pipeline": r.get("pipeline", "p"),
                "frames": r.get("frames"),
                "status": r.get("status", "ok"),
                "metrics": r.get("metrics", {}),
                "seconds_total": r.get("seconds", 1.0),
                "peak_rss_mb": 100.0,
            }
        )
    return {"difftex_bench_results": 1, "runs": full}


def test_compare_judges_direction_threshold_and_status():
    old = _results(
        [
            {
                "metrics": {
                    "diffuse_mse": 10.0,
                    "texture_ssim": 0.90,
                    "corner_error_px": 0.50,
                    "highlight_pixels": 100,
                }
            },
            {"scene": "t", "metrics": {"diffuse_mse": 5.0}},
            {"scene": "gone"},
        ]
    )
    new = _results(
        [
            {
                "metrics": {
                    "diffuse_mse": 12.0,
                    "texture_ssim": 0.95,
                    "corner_error_px": 0.51,
                    "highlight_pixels": 300,
                }
            },
            {"scene": "t", "status": "failed"},
            {"scene": "fresh"},
        ]
    )
    cmp = compare_results(old, new, threshold=0.05)
    worse = {(c["run"], c["metric"]) for c in cmp["worse"]}
    better = {(c["run"], c["metric"]) for c in cmp["better"]}
    assert worse == {("s x p", "diffuse_mse"), ("t x p", "status")}
    assert better == {("s x p", "texture_ssim")}
    assert cmp["unchanged"] == 1  # corner error: +2 % is under the threshold
    assert cmp["only_old"] == ["gone x p"] and cmp["only_new"] == ["fresh x p"]
    text = "\n".join(format_comparison(cmp))
    assert "diffuse_mse 10.0 -> 12.0 (+20.0 %)" in text
    assert not compare_results(old, new, threshold=0.25)["better"]


def test_compare_ignores_timings_unless_asked():
    old = _results([{"seconds": 1.0, "metrics": {"diffuse_mse": 1.0}}])
    new = _results([{"seconds": 3.0, "metrics": {"diffuse_mse": 1.0}}])
    assert not compare_results(old, new)["worse"]
    worse = compare_results(old, new, resources=True)["worse"]
    assert [c["metric"] for c in worse] == ["seconds_total"]


# --------------------------------------------------------------------------- tables, pictures


def test_metric_table_marks_the_best_pipeline_per_scene():
    from difftex.bench.summary import metric_table

    rows = [
        {
            "scene": s,
            "pipeline": p,
            "frames": None,
            "status": st,
            "metrics": {"diffuse_mse": v, "texture_ssim": q},
        }
        for s, p, v, q, st in [
            ("a", "x", 3.0, 0.9, "ok"),
            ("a", "y", 2.0, 0.8, "ok"),
            ("b", "x", 5.0, 0.7, "ok"),
            ("b", "y", 1.0, 0.95, "failed"),
        ]
    ]
    lines = metric_table(rows, "diffuse_mse")
    assert lines[0] == "| pipeline | a | b |"
    assert lines[2] == "| x | 3.00 | **5.00** |"  # y failed on b: x is the best there
    assert lines[3] == "| y | **2.00** | failed |"
    ssim = metric_table(rows, "texture_ssim")
    assert ssim[2] == "| x | **0.9000** | **0.7000** |"


def test_scaling_table_and_plots_from_a_frame_sweep(tmp_path):
    from difftex.bench.plots import write_plots
    from difftex.bench.summary import scaling_table

    def row(scene, n, align):
        return {
            "id": f"{scene}{n}",
            "scene": scene,
            "pipeline": "p",
            "frames": n,
            "status": "ok",
            "metrics": {"diffuse_mse": 10.0 / n},
            "stages": [
                {"id": "align", "seconds": align, "cached": False},
                {"id": "fit", "seconds": 1.0, "cached": False},
            ],
            "seconds_total": align + 1.0,
            "peak_rss_mb": 100.0 + n,
            "frames_selected": n,
            "frames_kept": max(1, n // 5),
        }

    results = {
        "runs": [row("a", 5, 1.0), row("b", 5, 3.0), row("a", 30, 6.0)],
        "reference_times": {"label": "paper", "seconds": {"5": 43, "30": 150}},
    }
    lines = scaling_table(results)
    assert lines[2] == (
        "| frames | selected | kept | align | fit | total s | peak RSS MB | paper s |"
    )
    assert lines[4] == "| 5 | 5 | 1 | 2.00 | 1.00 | 3.00 | 105 | 43 |"  # mean of a and b
    assert lines[5] == "| 30 | 30 | 6 | 6.00 | 1.00 | 7.00 | 130 | 150 |"
    plots = write_plots(results, tmp_path)
    assert {"time against frame count", "error against frame count"} <= set(plots)
    assert all(cv2.imread(str(p)) is not None for p in plots.values())


def test_heat_map_is_dark_where_the_estimate_is_right():
    from difftex.bench.html import heat_map

    truth = np.full((60, 80, 3), 0.5, np.float32)
    est = truth.copy()
    est[30:40, 40:50] += 40 / 255.0  # beyond the 32-level scale
    corners = [[10, 10], [70, 10], [70, 50], [10, 50]]
    heat = heat_map(est, truth, corners).astype(int)
    black = cv2.applyColorMap(np.zeros((1, 1), np.uint8), cv2.COLORMAP_INFERNO)[0, 0]
    top = cv2.applyColorMap(np.full((1, 1), 255, np.uint8), cv2.COLORMAP_INFERNO)[0, 0]
    assert np.array_equal(heat[20, 20], black)
    assert np.array_equal(heat[35, 45], top)
    assert heat[2, 2].sum() < black.sum() + 1  # outside the quad: dimmed


# --------------------------------------------------------------------------- execution bits


def test_renderer_lookup(monkeypatch):
    from difftex.bench import execute

    monkeypatch.setenv(execute.RENDERER_ENV, "json:dumps")
    assert execute.find_renderer() is json.dumps
    monkeypatch.setenv(execute.RENDERER_ENV, "json:nothing_here")
    with pytest.raises(PluginError, match="DIFFTEX_RENDERER"):
        execute.find_renderer()
    monkeypatch.delenv(execute.RENDERER_ENV)
    monkeypatch.setattr(execute.metadata, "entry_points", lambda group: [])
    with pytest.raises(PluginError, match="no scene renderer"):
        execute.find_renderer()


def test_a_failing_run_is_recorded_not_raised(tmp_path):
    from difftex.bench.execute import run_combination

    task = {
        "id": "x",
        "pipeline": str(ROOT / "pipelines" / "numpy.yaml"),
        "capture": str(tmp_path / "no-capture"),
        "out": str(tmp_path / "run"),
        "overrides": [],
        "use_cache": False,
        "cache_dir": None,
        "debug": False,
        "task_file": str(tmp_path / "t.json"),
        "result_file": str(tmp_path / "r.json"),
        "log_file": str(tmp_path / "x.log"),
    }
    result = run_combination(task)
    assert result["status"] == "failed" and "no-capture" in result["error"]
    assert result["exit_code"] == 0 and result["peak_rss_mb"] > 10


def test_a_scene_that_fails_to_render_costs_its_runs_not_the_bench(
    tmp_path, sim_capture, monkeypatch
):
    """A renderer that crashes on one scene (the held-out bench once lost its last two
    families and every run to one refused draw): that scene's runs are recorded as errors
    naming the scene and its render log, the other scene's runs are made, and the summary
    and report are written."""
    from difftex.bench.execute import run_suite

    monkeypatch.setenv("DIFFTEX_RENDERER", "helpers:render_or_refuse")
    monkeypatch.setenv("DIFFTEX_TEST_CAPTURE", str(sim_capture))
    path = os.pathsep.join(p for p in (str(ROOT / "tests"), os.environ.get("PYTHONPATH")) if p)
    monkeypatch.setenv("PYTHONPATH", path)
    suite = write_suite(
        tmp_path,
        "name: partial\n"
        "scenes:\n"
        "  - ROOT/scenes/studio.yaml\n"
        "  - scene: ROOT/scenes/two_materials.yaml\n"
        "    name: broken\n"
        "pipelines: [ROOT/pipelines/numpy.yaml]\n",
    )
    results = run_suite(suite, tmp_path / "out", workers=1, progress=False)
    runs = {r["scene"]: r for r in results["runs"]}
    assert runs["studio"]["status"] == "ok", runs["studio"]["error"]
    assert runs["studio"]["metrics"]["diffuse_mse"] > 0
    broken = runs["broken"]
    assert broken["status"] == "error" and broken["capture"] is None
    assert "rendering scene 'broken' failed" in broken["error"]
    assert "crashed on this scene" in broken["error"] and "render-broken.log" in broken["error"]
    inputs = {i["name"]: i for i in results["inputs"]}
    assert inputs["broken"]["render_error"] == broken["error"]
    assert inputs["studio"]["render_error"] is None
    assert "was not rendered" in (tmp_path / "out" / "report.html").read_text()
    assert "crashed on this scene" in (tmp_path / "out" / "summary.md").read_text()


def test_output_folder_policy(tmp_path):
    from difftex.bench.execute import prepare_out_dir

    foreign = tmp_path / "theirs"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="did not write"):
        prepare_out_dir(foreign, overwrite=True)
    ours = tmp_path / "ours"
    prepare_out_dir(ours, overwrite=False)
    (ours / "results.json").write_text("{}")
    with pytest.raises(OutputError, match="--overwrite"):
        prepare_out_dir(ours, overwrite=False)
    prepare_out_dir(ours, overwrite=True)
    assert not (ours / "results.json").exists()


# --------------------------------------------------------------------------- the quick suite


@pytest.fixture(scope="module")
def renderer_env():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DIFFTEX_RENDERER", ADAPTER)
        yield


@pytest.fixture(scope="module")
def quick(tmp_path_factory, renderer_env):
    from difftex.bench.execute import run_suite

    out = tmp_path_factory.mktemp("bench") / "quick"
    results = run_suite(QUICK, out, workers=1, progress=False)
    return results, out


def test_quick_suite_meets_its_expectations(quick):
    results, _ = quick
    assert results["settings"]["executor"] == "serial"
    assert [r["status"] for r in results["runs"]] == ["ok"] * 6, [
        r["error"] for r in results["runs"]
    ]
    failed = [c for c in results["checks"] if not c["ok"]]
    assert not failed, failed
    checked = {c["id"] for c in results["checks"]}
    assert checked == {r["id"] for r in results["runs"]}
    for row in results["runs"]:
        assert row["frames_selected"] == 13 and 3 <= row["frames_kept"] <= 6
        assert row["seconds_total"] > 0 and row["peak_rss_mb"] > row["baseline_rss_mb"] > 10
        assert [s["id"] for s in row["stages"]][:2] == ["select", "align"]
        assert not any(s["cached"] for s in row["stages"])  # the suite runs uncached


def test_quick_expectations_catch_a_broken_compositor(quick):
    """The bounds for the paper's method fail on the median baseline's (real) outputs."""
    results, _ = quick
    suite = load_suite(QUICK)
    for combo in suite.combinations():
        if combo.pipeline.name != "baseline-median":
            continue
        row = next(r for r in results["runs"] if r["id"] == combo.id)
        as_default = dict(row, pipeline="default")
        default_exps = [
            e
            for e in suite.expectations
            if e.pipelines == ("default", "numpy") and combo.input.name in e.scenes
        ]
        bad = [c for c in check_row(as_default, default_exps) if not c["ok"]]
        assert {"diffuse_mse", "texture_mse_aligned"} <= {c["metric"] for c in bad}


def test_quick_metrics_are_those_of_report_json(quick):
    results, out = quick
    for row in results["runs"]:
        report = json.loads((out / row["out"] / "report.json").read_text())
        assert row["metrics"] == report["metrics"]
        assert row["used"] == report["frames"]["used"]


def test_quick_outputs_files(quick):
    results, out = quick
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["id"] for r in rows] == [r["id"] for r in results["runs"]]
    assert float(rows[0]["diffuse_mse"]) == results["runs"][0]["metrics"]["diffuse_mse"]
    assert {"seconds_align", "seconds_fit", "peak_rss_mb", "frames_kept"} <= set(rows[0])
    summary = (out / "summary.md").read_text()
    for heading in (
        "## texture_mse_aligned",
        "## diffuse_mse",
        "## corner_error_px",
        "## Time and memory",
        "## Checks",
    ):
        assert heading in summary
    assert summary.count("**") >= 2 * 7 * 2  # a best value per scene per metric
    assert load_results(out)["runs"] == json.loads((out / "results.json").read_text())["runs"]


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images: list[dict] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs))


def test_quick_report_embeds_every_picture(quick):
    results, out = quick
    page = (out / "report.html").read_text()
    parser = _Images()
    parser.feed(page)
    n_plots = len(list((out / "plots").glob("*.png")))
    per_input, per_run = 3, 4  # reference, truth, truth texture | diffuse, heat, mask, tex
    assert len(parser.images) == n_plots + 2 * per_input + 6 * per_run
    for img in parser.images:
        assert img["src"].startswith("data:image/"), img.get("alt")
        data = base64.b64decode(img["src"].split(",", 1)[1])
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and decoded.shape[1] >= 300, img.get("alt")
    assert n_plots >= 2 and "<table>" in page


def test_quick_on_two_dask_workers_matches_serial(quick, tmp_path, renderer_env):
    pytest.importorskip("dask.distributed")
    from difftex.bench.execute import run_suite

    serial, _ = quick
    parallel = run_suite(QUICK, tmp_path / "dask", workers=2, progress=False, write_report=False)
    assert parallel["settings"]["executor"] == "dask LocalCluster, 2 workers"
    assert "seconds_total" not in COMPARABLE_FIELDS and "peak_rss_mb" not in COMPARABLE_FIELDS
    assert [comparable(r) for r in parallel["runs"]] == [comparable(r) for r in serial["runs"]]


def test_bench_command_compares_results(quick, tmp_path, capsys):
    from difftex.bench.cli import register, run_command

    results, out = quick
    worse = copy.deepcopy(results)
    worse["runs"][0]["metrics"]["diffuse_mse"] *= 1.5
    (tmp_path / "new.json").write_text(json.dumps(worse))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(
        [
            "bench",
            "--compare",
            str(out / "results.json"),
            str(tmp_path / "new.json"),
            "--fail-on-worse",
        ]
    )
    assert run_command(args) == 3
    text = capsys.readouterr().out
    assert "worse: 1" in text and "studio x default: diffuse_mse" in text
    with pytest.raises(DifftexError, match="nothing to do"):
        run_command(parser.parse_args(["bench", "--compare", str(out / "results.json")]))
