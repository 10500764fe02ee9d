"""The runner knows no slot name: products and report fragments come from the stages, progress
and stop points are hooks (difftex/hooks.py)."""

from __future__ import annotations

import ast
import inspect
import json

import cv2
import framework_stages as fs
import numpy as np
import pytest
from helpers import write_capture

from difftex import runner
from difftex.artifacts import Image, Selection
from difftex.capture import Capture, open_capture
from difftex.hooks import STOP_ENV, HookManager, NullHooks, StopPoints
from difftex.pipeline import load_pipeline
from difftex.registry import Registry
from difftex.runner import run_pipeline
from difftex.stage import Stage

SLOT_NAMES = (
    "selection",
    "alignment",
    "scores",
    "diffuse",
    "mask",
    "quad",
    "texture",
    "confidence",
)


def test_runner_source_names_no_slot():
    """No string in difftex/runner.py (docstrings included) names a stage slot."""
    tree = ast.parse(inspect.getsource(runner))
    strings = [
        node.value.lower()
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
    ]
    assert strings
    found = {name for name in SLOT_NAMES for text in strings if name in text}
    assert not found, found


class Choose(Stage):
    name = "other.choose"
    summary = "the first two usable frames, under another slot name"
    inputs = {"capture": Capture}
    outputs = {"picked": Selection}

    def run(self, ctx, capture):
        return {"picked": Selection(capture.usable[:2])}


class Blend(Stage):
    name = "other.blend"
    summary = "mean of the picked frames as the run's diffuse image and texture"
    inputs = {"capture": Capture, "picked": Selection}
    outputs = {"albedo": Image, "flat": Image, "sheet": Image}
    products = {"albedo": "diffuse.png", "sheet": "texture.png"}

    def run(self, ctx, capture, picked):
        mean = np.mean([capture.load(i) for i in picked.indices], axis=0)
        return {
            "albedo": Image(mean, info={"frames_used": list(picked.indices)}),
            "flat": Image(np.zeros_like(mean)),
            "sheet": Image(mean[:8, :12].copy()),
        }

    def report_fragment(self, outputs):
        return {**super().report_fragment(outputs), "blend": {"frames": 2}}


class Silent(Stage):
    name = "other.silent"
    summary = "an image no product names, and no fragment"
    inputs = {"albedo": Image}
    outputs = {"albedo": Image}

    def run(self, ctx, albedo):
        return {"albedo": Image(np.ones_like(albedo.pixels))}

    def report_fragment(self, outputs):
        return {}


OTHER = """\
difftex_pipeline: 1
stages:
  - id: choose
    use: other.choose
  - id: blend
    use: other.blend
  - id: silent
    use: other.silent
"""


@pytest.fixture
def other(tmp_path):
    registry = Registry()
    for cls in (Choose, Blend, Silent):
        registry.add(cls, "tests")
    cap = open_capture(write_capture(tmp_path / "cap", n_frames=4))
    pipe = tmp_path / "p.yaml"
    pipe.write_text(OTHER)
    return load_pipeline(pipe, registry), cap, tmp_path


@pytest.mark.slow
def test_other_slot_names_still_make_products_and_report(other):
    pipeline, cap, tmp = other
    report = run_pipeline(pipeline, cap, tmp / "out", use_cache=False, debug=False)
    out = tmp / "out"
    # the texture product also makes texture.exr and material.gltf (difftex.products.run_files)
    assert sorted(p.name for p in out.iterdir()) == [
        "diffuse.png",
        "material.gltf",
        "report.json",
        "texture.exr",
        "texture.png",
    ]
    diffuse = cv2.imread(str(out / "diffuse.png")).astype(float) / 255
    mean = np.mean([cap.load(i) for i in (0, 1)], axis=0)
    # the blend's image, not the silent stage's later image that no product names
    assert np.abs(diffuse - mean).max() <= 0.5 / 255 + 1e-6
    assert cv2.imread(str(out / "texture.png")).shape[:2] == (8, 12)
    assert report["texture_size"] == [12, 8]
    assert report["frames"]["selected"] == [0, 1] and report["frames"]["used"] == [0, 1]
    assert report["frames"]["dropped"] == {"2": "not selected", "3": "not selected"}
    assert report["blend"] == {"frames": 2}
    assert json.loads((out / "report.json").read_text())["blend"] == {"frames": 2}


def test_a_fragment_never_replaces_the_frameworks_keys(other):
    pipeline, cap, tmp = other

    class Greedy(Blend):
        def report_fragment(self, outputs):
            return {"seed": 99, "stages": [], "extra": 1}

    pipeline.stages[1].cls = Greedy
    report = run_pipeline(pipeline, cap, tmp / "out", use_cache=False, debug=False)
    assert report["seed"] == pipeline.seed and len(report["stages"]) == 3
    assert report["extra"] == 1


class Recorder:
    """Records every hook call (a hook need not implement every point)."""

    def __init__(self):
        self.calls = []

    def before_run(self, pipeline, total):
        self.calls.append(("before_run", total))

    def frames(self, items, total, desc):
        self.calls.append(("frames", desc))
        yield from items

    def after_stage(self, index, total, spec, seconds, cached):
        self.calls.append(("after_stage", spec.id, cached))

    def before_commit(self):
        self.calls.append(("before_commit",))

    def before_report(self):
        assert not (self.out / "report.json").exists() and (self.out / "diffuse.png").exists()
        self.calls.append(("before_report",))

    def after_run(self):
        self.calls.append(("after_run",))


def test_hooks_are_called_at_each_point(tmp_path):
    registry = Registry()
    for cls in fs.ALL:
        registry.add(cls, "tests")
    cap = open_capture(write_capture(tmp_path / "cap", n_frames=3))
    pipe = tmp_path / "p.yaml"
    pipe.write_text(
        "difftex_pipeline: 1\nstages:\n  - id: pick\n    use: test.pick\n"
        "  - id: mean\n    use: test.mean\n"
    )
    pipeline = load_pipeline(pipe, registry)
    first, second = Recorder(), Recorder()
    first.out = second.out = tmp_path / "out"
    run_pipeline(
        pipeline, cap, tmp_path / "out", cache_dir=tmp_path / "cache", hooks=[first, second]
    )
    expected = [
        ("before_run", 2),
        ("after_stage", "pick", False),
        ("frames", "mean"),
        ("after_stage", "mean", False),
        ("before_commit",),
        ("before_report",),
        ("after_run",),
    ]
    assert first.calls == expected and second.calls == expected
    # one partial hook, on a rerun from the cache (no frames loop runs)
    partial = type(
        "Partial",
        (),
        {"after_stage": lambda self, i, n, spec, s, cached: seen.append((spec.id, cached))},
    )()
    seen: list = []
    run_pipeline(pipeline, cap, tmp_path / "again", cache_dir=tmp_path / "cache", hooks=partial)
    assert seen == [("pick", True), ("mean", True)]


def test_after_run_reaches_every_hook_when_the_run_fails(tmp_path):
    registry = Registry()
    for cls in fs.ALL:
        registry.add(cls, "tests")
    cap = open_capture(write_capture(tmp_path / "cap", n_frames=3))
    pipe = tmp_path / "p.yaml"
    pipe.write_text("difftex_pipeline: 1\nstages:\n  - id: bad\n    use: test.broken\n")
    rec = Recorder()
    with pytest.raises(runner.InternalError):
        run_pipeline(
            load_pipeline(pipe, registry), cap, tmp_path / "out", use_cache=False, hooks=[rec]
        )
    assert rec.calls == [("before_run", 1), ("after_run",)]


def test_manager_fans_out_and_null_hooks_do_nothing():
    order = []

    class Wrap(NullHooks):
        def __init__(self, tag):
            self.tag = tag

        def frames(self, items, total, desc):
            for item in items:
                order.append(self.tag)
                yield item

    manager = HookManager([Wrap("outer"), None, Wrap("inner")])
    assert list(manager.frames([1, 2], 2, "x")) == [1, 2]
    assert order == ["inner", "outer", "inner", "outer"]
    assert list(NullHooks().frames(iter([3]), 1, "x")) == [3]
    HookManager().after_stage(1, 1, None, 0.0, False)  # no hooks: nothing happens


def test_stop_points_only_from_their_variable(monkeypatch):
    monkeypatch.delenv(STOP_ENV, raising=False)
    assert StopPoints.from_env() is None
    monkeypatch.setenv(STOP_ENV, "commit")
    hook = StopPoints.from_env()
    assert hook is not None and hook.at == "commit"
    stopped = []
    monkeypatch.setattr(hook, "_point", stopped.append)
    hook.after_stage(1, 1, type("S", (), {"id": "fit"})(), 0.0, False)
    hook.before_commit()
    hook.before_report()
    assert stopped == ["stage:fit", "commit", "commit:report"]
    assert "environ" not in inspect.getsource(runner)
