"""The same inputs and seed give byte-identical outputs: across processes (with different hash
seeds, so nothing may depend on set or dict-of-str iteration order), for the OpenCL default
pipeline and the numpy reference pipeline, without the cache; and ``difftex bench`` with one
worker and with two, when the bench command is installed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import without_timings

from difftex.cli import build_parser

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
REPO = Path(__file__).resolve().parent.parent


def run(pipeline: str, capture: Path, out: Path, cache: Path, hash_seed: str) -> dict:
    env = {**os.environ, "DIFFTEX_CACHE_DIR": str(cache), "PYTHONHASHSEED": hash_seed}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "difftex",
            "-q",
            "run",
            str(REPO / "pipelines" / f"{pipeline}.yaml"),
            "--capture",
            str(capture),
            "--out",
            str(out),
            "--no-cache",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return {
        p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
    }


@pytest.mark.parametrize("pipeline", ["default", "numpy"])
def test_same_inputs_same_bytes(sim_capture, tmp_path, pipeline):
    first = run(pipeline, sim_capture, tmp_path / "a", tmp_path / "cache", "1")
    second = run(pipeline, sim_capture, tmp_path / "b", tmp_path / "cache", "2")
    assert sorted(first) == sorted(second)
    assert {"texture.png", "diffuse.png", "report.json"} <= set(first)
    for name in first:
        if name not in ("report.json", "report.html"):  # both show the durations
            assert first[name] == second[name], name  # debug pictures included
    reports = [without_timings(json.loads(files["report.json"])) for files in (first, second)]
    assert reports[0] == reports[1]


def bench_installed() -> bool:
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    return "bench" in commands


@pytest.mark.skipif(
    not bench_installed(),
    reason="the 'difftex bench' command is not declared (difftex.commands entry point 'bench')",
)
def test_bench_with_one_and_two_workers_gives_the_same_results(tmp_path):
    suite = tmp_path / "suite.yaml"
    suite.write_text(f"""difftex_suite: 1
name: determinism
scene_set: {{camera.width: 320, camera.height: 240, trajectory.frames: 12, render.spp: 4,
            render.supersample: 2}}
scenes: [{REPO / "scenes" / "studio.yaml"}]
pipelines: [{REPO / "pipelines" / "default.yaml"}, {REPO / "pipelines" / "numpy.yaml"}]
""")
    results = []
    for workers in (1, 2):
        out = tmp_path / f"bench{workers}"
        env = {**os.environ, "DIFFTEX_CACHE_DIR": str(tmp_path / "cache")}
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "difftex",
                "-q",
                "bench",
                str(suite),
                "--out",
                str(out),
                "--workers",
                str(workers),
                "--no-cache",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert proc.returncode in (0, 3), proc.stderr
        runs = json.loads((out / "results.json").read_text())["runs"]
        results.append(
            {
                r["id"]: (
                    without_timings(r.get("metrics")),
                    {
                        n: (out / "runs" / r["id"] / n).read_bytes()
                        for n in ("texture.png", "diffuse.png")
                        if (out / "runs" / r["id"] / n).exists()
                    },
                )
                for r in runs
            }
        )
    assert results[0] == results[1]
