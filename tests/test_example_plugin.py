"""A third-party package registers a stage through the entry point and runs in a pipeline."""

from __future__ import annotations

import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import framework_stages as fs
import pytest
from helpers import write_capture

from difftex.capture import open_capture
from difftex.pipeline import load_pipeline
from difftex.registry import Registry
from difftex.runner import run_pipeline

pytestmark = pytest.mark.slow  # installs the example package: not in the quick run (-m "not slow")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "difftex-plugin-example"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    target = tmp_path_factory.mktemp("site")
    source = tmp_path_factory.mktemp("src") / EXAMPLE.name  # the build writes beside the source
    shutil.copytree(EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(target),
            str(source),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    return target


def test_example_plugin_is_discovered_and_runs(installed, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(installed))
    metadata.distributions.cache_clear() if hasattr(metadata.distributions, "cache_clear") else None
    registry = Registry()
    registry.load_entry_points()
    assert "selector.every_nth" in registry.names()
    entry = [e for e in registry.entries() if e.name == "selector.every_nth"][0]
    assert entry.source == "difftex-plugin-example"
    registry.add(fs.MeanImage, "tests")
    pipe = tmp_path / "p.yaml"
    pipe.write_text(
        "difftex_pipeline: 1\nstages:\n  - id: select\n    use: selector.every_nth\n"
        "    with: {step: 3}\n  - id: mean\n    use: test.mean\n"
    )
    cap = open_capture(write_capture(tmp_path / "cap", n_frames=7))
    report = run_pipeline(
        load_pipeline(pipe, registry), cap, tmp_path / "out", cache_dir=tmp_path / "cache"
    )
    assert report["frames"]["selected"] == [0, 3, 6]
    assert report["stages"][0]["plugin"] == "selector.every_nth"


def test_example_plugin_listed_by_the_cli(installed):
    env = {"PYTHONPATH": str(installed), "PATH": "/usr/bin:/bin"}
    import os

    env = {**os.environ, **env}
    out = subprocess.run(
        [sys.executable, "-m", "difftex", "plugins"], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0
    assert "selector.every_nth  [difftex-plugin-example]" in out.stdout
    assert "step (int, default 2)" in out.stdout
