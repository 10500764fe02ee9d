"""Runs killed with SIGKILL at chosen points leave no partial output, and the next run finishes
from the stage cache with outputs byte-identical to an uninterrupted run.

Runs stop themselves at a named point through the ``DIFFTEX_TEST_STOP_AT`` variable, which the
CLI turns into a :class:`difftex.hooks.StopPoints` hook ("stage:ID" after a stage is computed
and cached, "commit"
with everything staged, "commit:report" with the pictures moved into OUT but not report.json);
one more is killed as soon as it logs the end of its second stage, i.e. somewhere inside the
third stage's computation.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import pytest
from helpers import Run, needs_posix_proc, without_timings

from difftex.outdir import LOCK, STAGING

STAGES = ["select", "align", "score", "composite", "segment", "fit", "reproject"]
pytestmark = [needs_posix_proc, pytest.mark.slow]  # full runs killed and resumed


def assert_no_partial_outputs(out: Path, reference: Path) -> None:
    """OUT holds no report.json, and any picture in it is complete (the run's final bytes)."""
    assert not (out / "report.json").exists()
    for name in ("texture.png", "diffuse.png"):
        if (out / name).exists():
            assert (out / name).read_bytes() == (reference / name).read_bytes(), name
            assert cv2.imread(str(out / name)) is not None


@pytest.fixture(scope="module")
def reference_run(sim_capture, tmp_path_factory):
    """One uninterrupted run without the cache: the bytes every resumed run must reproduce."""
    root = tmp_path_factory.mktemp("reference")
    rc, err, seconds = Run(sim_capture, root / "out", root / "cache", "--no-cache").finish()
    assert rc == 0, err
    return root / "out", seconds


STOP_POINTS = {"stage:align": 2, "stage:composite": 4, "commit": 7, "commit:report": 7}


@pytest.mark.parametrize("point", list(STOP_POINTS))
def test_killed_at_a_stop_point_then_resumed(sim_capture, tmp_path, reference_run, point):
    reference, full_seconds = reference_run
    out, cache = tmp_path / "out", tmp_path / "cache"
    run = Run(sim_capture, out, cache, stop_at=point)
    run.wait_for(rf"stopped at {re.escape(point)} \(")
    assert run.stopped()
    run.kill()
    assert_no_partial_outputs(out, reference)
    assert (out / LOCK).exists()  # left by the killed run: taken over below
    if point == "commit:report":
        # the pictures are in place but report.json is not: an incomplete run, not replaced
        # without being asked
        assert (out / "texture.png").exists()
        rc, err, _ = Run(sim_capture, out, cache).finish()
        assert rc == 2 and "incomplete run" in err and "--overwrite" in err, err
        assert_no_partial_outputs(out, reference)
        resumed = Run(sim_capture, out, cache, "--overwrite")
    else:
        assert (out / STAGING).exists()
        resumed = Run(sim_capture, out, cache)
    rc, err, seconds = resumed.finish()
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in reference.iterdir())
    for name in ("texture.png", "diffuse.png"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    report = json.loads((out / "report.json").read_text())
    expected = json.loads((reference / "report.json").read_text())
    assert without_timings(report) == without_timings(expected)
    cached = [s["id"] for s in report["stages"] if s["cached"]]
    assert cached == STAGES[: STOP_POINTS[point]], cached
    print(
        f"\n{point}: resumed in {seconds:.1f} s, uncached full run {full_seconds:.1f} s, "
        f"{len(cached)} of {len(STAGES)} stages from the cache"
    )


def test_killed_inside_a_stage_then_resumed(sim_capture, tmp_path, reference_run):
    """Killed while the third stage computes (no hook): the two finished stages are reused."""
    reference, _ = reference_run
    out, cache = tmp_path / "out", tmp_path / "cache"
    run = Run(sim_capture, out, cache)
    run.wait_for(r"\[2/7\] align")
    run.kill()
    assert_no_partial_outputs(out, reference)
    assert not (out / "texture.png").exists()
    rc, err, _ = Run(sim_capture, out, cache).finish()
    assert rc == 0, err
    report = json.loads((out / "report.json").read_text())
    cached = [s["id"] for s in report["stages"] if s["cached"]]
    assert cached[:2] == ["select", "align"], cached
    for name in ("texture.png", "diffuse.png"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert without_timings(report) == without_timings(
        json.loads((reference / "report.json").read_text())
    )


def test_a_killed_overwrite_keeps_the_old_run_or_none(sim_capture, tmp_path, reference_run):
    """--overwrite over a previous run, killed just before the commit: the previous run is
    still whole (its report.json and pictures untouched)."""
    reference, _ = reference_run
    out, cache = tmp_path / "out", tmp_path / "cache"
    assert Run(sim_capture, out, cache).finish()[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    run = Run(sim_capture, out, cache, "--overwrite", "--set", "fit.restarts=3", stop_at="commit")
    run.wait_for(r"stopped at commit \(")
    run.kill()
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != LOCK}
    assert after == before
