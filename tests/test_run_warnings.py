"""Run warnings (difftex/run_warnings.py): raised by stages through ctx.warn (also when served
from the cache) and by the framework from the report and products; listed in report.json,
printed once, and `run --strict` exits 3 after writing the complete outputs."""

from __future__ import annotations

import json
import logging
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import write_capture
from warning_stages import PIPE, Mean, Pick

from difftex import cli, products, run_warnings
from difftex.artifacts import Image, Quad, Selection
from difftex.capture import open_capture
from difftex.pipeline import load_pipeline
from difftex.registry import Registry
from difftex.run_warnings import RunWarning
from difftex.runner import run_pipeline
from difftex.stage import StageContext


@pytest.fixture
def setup(tmp_path):
    registry = Registry()
    for cls in (Pick, Mean):
        registry.add(cls, "tests")
    (tmp_path / "p.yaml").write_text(PIPE)
    return registry, tmp_path


def _codes(report):
    return [w["code"] for w in report.get("warnings", [])]


def test_stage_warning_record_and_cache(setup, caplog):
    registry, tmp = setup
    cap = open_capture(write_capture(tmp / "cap", n_frames=4))
    pipeline = load_pipeline(tmp / "p.yaml", registry)
    with caplog.at_level(logging.WARNING, logger="difftex"):
        first = run_pipeline(pipeline, cap, tmp / "a", cache_dir=tmp / "cache")
    lines = [r.getMessage() for r in caplog.records if "warning:" in r.getMessage()]
    assert lines == ["warning: mean: the mean is not a minimum"]  # printed once
    want = {
        "code": "not_minimum",
        "message": "the mean is not a minimum",
        "stage": "mean",
        "picture": "debug/mean-why.png",
    }
    assert first["warnings"] == [want]
    assert (tmp / "a" / "debug" / "mean-why.png").is_file()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="difftex"):
        again = run_pipeline(pipeline, cap, tmp / "b", cache_dir=tmp / "cache")
    assert all(s["cached"] for s in again["stages"])
    assert again["warnings"] == [want]  # from the cache entry, not lost
    assert [r.getMessage() for r in caplog.records if "warning:" in r.getMessage()] == [
        "warning: mean: the mean is not a minimum"
    ]
    on_disk = json.loads((tmp / "b" / "report.json").read_text())
    assert on_disk["warnings"] == [want]


def test_frame_count_warnings(setup):
    registry, tmp = setup
    cap = open_capture(write_capture(tmp / "cap", n_frames=4))
    for count, expect in ((1, "only_reference"), (2, "few_frames"), (3, None)):
        pipeline = load_pipeline(tmp / "p.yaml", registry, overrides=[f"pick.count={count}"])
        report = run_pipeline(pipeline, cap, tmp / f"out{count}", use_cache=False, debug=False)
        codes = _codes(report)
        assert ("only_reference" in codes) == (expect == "only_reference"), codes
        assert ("few_frames" in codes) == (expect == "few_frames"), codes
        # without debug pictures the stage's warning names no picture
        assert {
            "code": "not_minimum",
            "message": "the mean is not a minimum",
            "stage": "mean",
        } in report["warnings"]


def test_no_intrinsics_only_when_orientations_are_used(setup):
    registry, tmp = setup
    pipeline = load_pipeline(tmp / "p.yaml", registry)
    oriented = open_capture(write_capture(tmp / "c1", camera=False))
    plain = open_capture(write_capture(tmp / "c2", camera=False, orientations=False))
    assert "no_intrinsics" in _codes(
        run_pipeline(pipeline, oriented, tmp / "o1", use_cache=False, debug=False)
    )
    assert "no_intrinsics" not in _codes(
        run_pipeline(pipeline, plain, tmp / "o2", use_cache=False, debug=False)
    )


def test_strict_exits_3_after_complete_outputs(setup, monkeypatch, capsys):
    registry, tmp = setup
    cap = write_capture(tmp / "cap", n_frames=4)
    monkeypatch.setattr("difftex.pipeline.default_registry", lambda: registry)
    base = ["run", str(tmp / "p.yaml"), "--capture", str(cap), "--no-cache"]
    assert cli.main(base + ["--out", str(tmp / "lenient")]) == 0
    assert cli.main(base + ["--out", str(tmp / "strict"), "--strict"]) == 3
    err = capsys.readouterr().err
    assert err.count("difftex: warning: mean: the mean is not a minimum") == 2
    assert "strict: 1 warning (not_minimum): exit 3" in err
    report = json.loads((tmp / "strict" / "report.json").read_text())
    for rel in report["outputs"]:  # every recorded output is there: the run is complete
        assert (tmp / "strict" / rel).is_file(), rel
    assert "report.html" in report["outputs"]
    # -q: no warning lines (errors only), the status still says so
    assert cli.main(base + ["--out", str(tmp / "quiet"), "--strict", "-q"]) == 3
    assert "warning:" not in capsys.readouterr().err


def test_context_warn_api():
    ctx = StageContext("seg", debug_writer=lambda name, image: None)
    ctx.warn("plain")
    ctx.warn("tiny", code=run_warnings.MASK_TINY, picture=("tiny", np.zeros((2, 2))))
    assert ctx.warnings == ["plain", "tiny"]  # the messages, as before
    assert ctx.run_warnings == [
        RunWarning("stage", "plain", "seg"),
        RunWarning("mask_tiny", "tiny", "seg", "debug/seg-tiny.png"),
    ]
    quiet = StageContext("seg")  # no debug pictures: the warning names none
    quiet.warn("tiny", code=run_warnings.MASK_TINY, picture=("tiny", np.zeros((2, 2))))
    assert quiet.run_warnings[0].picture is None


def test_json_round_trip_and_old_cache_entries():
    w = RunWarning("glare_left", "m", None, "debug/glare_left.png")
    assert RunWarning.from_json(w.to_json()) == w
    assert RunWarning.from_json("old text", "fit") == RunWarning("stage", "old text", "fit")
    assert run_warnings.unique([w, w, RunWarning("x", "m")]) == [w, RunWarning("x", "m")]


def _chosen(conf=None, diffuse=None, size=40, info=None):
    diffuse = np.full((size, size, 3), 0.4, np.float32) if diffuse is None else diffuse
    chosen = {
        products.DIFFUSE: Image(diffuse),
        products.CORNERS: Quad(np.array([[9.5, 9.5], [29.5, 9.5], [29.5, 29.5], [9.5, 29.5]]), 1.0),
    }
    if conf is not None:
        chosen[products.CONFIDENCE] = Image(
            np.repeat(conf[..., None], 3, axis=2), info=info or {"frames_used": 5, "min_support": 2}
        )
    return chosen


def test_glare_left_from_the_confidence_map():
    conf = np.full((40, 40), 0.8, np.float32)
    conf[10:20, 10:15] = 1 / 5  # one frame of five agrees: unconfirmed (50 of 400 sample px)
    conf[0:5, 0:5] = 0.0  # outside the sample: does not count
    warning, picture, figures = run_warnings.glare_left(None, _chosen(conf), products)
    assert warning.code == "glare_left" and warning.picture == "debug/glare_left.png"
    assert figures["share"] == pytest.approx(50 / 400)
    assert "12.5% of the sample" in warning.message
    red = np.all(picture == (0, 0, 255), axis=2)
    assert red.sum() == 50 and red[10:20, 10:15].all()
    conf[10:20, 10:15] = 2 / 5  # two agree: confirmed
    assert run_warnings.glare_left(None, _chosen(conf), products)[0] is None


def test_glare_left_estimate_without_confidence():
    img = np.full((40, 40, 3), 0.4, np.float32)
    img[12:16, 12:16] = 1.0  # clipped in every frame kept: 16 of 400 px = 4 %
    img[0:8, 0:8] = 1.0  # outside the sample
    warning, picture, figures = run_warnings.glare_left(None, _chosen(diffuse=img), products)
    assert warning is not None and figures["share"] == pytest.approx(0.04)
    img[12:16, 12:16] = 0.9
    assert run_warnings.glare_left(None, _chosen(diffuse=img), products)[0] is None


def test_run_level_judgement():
    frames = [SimpleNamespace(orientation=None)] * 5
    cap = SimpleNamespace(frames=frames, camera=None)
    only = run_warnings.run_level({"frames": {"used": [0], "total": 5}}, cap)
    assert [w.code for w in only] == ["only_reference"]
    assert "only frame 0 of 5 used" in only[0].message
    few = run_warnings.run_level({"frames": {"used": [0, 3, 4], "total": 5}}, cap, min_frames=4)
    assert [w.code for w in few] == ["few_frames"]
    assert run_warnings.run_level({"frames": {"used": [0, 1, 2], "total": 5}}, cap) == []


# --------------------------------------------------------------------------- stage warnings


def test_selector_without_imu_warns(tmp_path):
    from plugins.select.selector import HemisphereSelector

    plain = open_capture(write_capture(tmp_path / "c", n_frames=4, orientations=False))
    ctx = StageContext("select", HemisphereSelector.defaults())
    HemisphereSelector().run(ctx, plain)
    assert [w.code for w in ctx.run_warnings] == ["no_imu"]
    oriented = open_capture(write_capture(tmp_path / "o", n_frames=4))
    ctx = StageContext("select", HemisphereSelector.defaults())
    HemisphereSelector().run(ctx, oriented)
    assert ctx.run_warnings == []


def test_guided_matcher_without_imu_warns(tmp_path, monkeypatch):
    from difftex.artifacts import Alignment
    from plugins.align import guided

    plain = open_capture(write_capture(tmp_path / "c", n_frames=3, orientations=False))
    # the SIFT part is not under test: it returns the identity for every frame
    monkeypatch.setattr(
        guided.SiftMatcher,
        "run",
        lambda self, ctx, capture, selection: {
            "alignment": Alignment(homographies={i: np.eye(3) for i in selection.indices})
        },
    )
    ctx = StageContext("align", guided.GuidedSiftMatcher.defaults())
    guided.GuidedSiftMatcher().run(ctx, plain, Selection([0, 1, 2]))
    assert [w.code for w in ctx.run_warnings] == ["no_imu"]
    assert "plain SIFT" in ctx.warnings[0]


@pytest.mark.parametrize(
    "area,touches,codes",
    [(0.30, [], []), (0.015, [], ["mask_tiny"]), (0.30, ["left", "top"], ["mask_touches_border"])],
)
def test_segmenter_mask_warnings(tmp_path, area, touches, codes):
    from difftex.plugins.segment.floodfill import (
        FloodfillSegmenter,
        SegmenterConfig,
        check_segmentation,
    )

    cap = open_capture(write_capture(tmp_path / "c", n_frames=1))
    params = dict(FloodfillSegmenter.defaults(), fill_check=False)
    config = SegmenterConfig.from_params(params)
    record = {
        "area_fraction": area,
        "touches_border": touches,
        "border_inlier_fraction": 0.9,
        "outline_border_fraction": 0.0,
        "background_lab_sd": [1.0, 1.0, 1.0],
    }
    ctx = StageContext("segment", params)
    check_segmentation(ctx, cap, record, config)
    assert [w.code for w in ctx.run_warnings] == codes
    if touches:
        assert "left, top edge" in ctx.warnings[0]


def test_glare_left_ignores_thin_lines_of_disagreement():
    """Edges the alignment missed by a pixel disagree along lines: not glare."""
    conf = np.full((400, 400), 0.8, np.float32)
    conf[100:300:20, 100:300] = 0.0  # one-pixel lines, 10 % of the sample
    chosen = _chosen(conf)
    chosen[products.CORNERS] = Quad(
        np.array([[99.5, 99.5], [299.5, 99.5], [299.5, 299.5], [99.5, 299.5]]), 1.0
    )
    chosen[products.DIFFUSE] = Image(np.full((400, 400, 3), 0.4, np.float32))
    warning, _, figures = run_warnings.glare_left(None, chosen, products)
    assert warning is None and figures["share"] == 0.0
    conf[150:180, 150:200] = 0.0  # a blob: 1500 of 40000 px
    chosen[products.CONFIDENCE] = _chosen(conf)[products.CONFIDENCE]
    warning, _, figures = run_warnings.glare_left(None, chosen, products)
    assert warning is not None and figures["share"] == pytest.approx(1500 / 40000, abs=2e-3)
