"""Runs at the same time: two into one OUT (one proceeds, the other is refused with exit 2),
and runs sharing one stage cache (each result correct; cache entries are written atomically).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import PIPELINE, Run, needs_posix_proc, without_timings

from difftex.artifacts import Image
from difftex.cache import StageCache
from difftex.cli import main
from difftex.outdir import LOCK, OutputDir

# the same POSIX and /proc needs as test_interrupted_runs.py; full runs at the same time
pytestmark = [needs_posix_proc, pytest.mark.slow]


def cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["-q", *argv])
    return rc, err.getvalue()


def outputs(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in ("texture.png", "diffuse.png")}


@pytest.fixture(scope="module")
def reference(sim_capture, tmp_path_factory):
    root = tmp_path_factory.mktemp("reference")
    rc, err, _ = Run(sim_capture, root / "out", root / "cache", "--no-cache").finish()
    assert rc == 0, err
    return root / "out"


def test_a_second_run_into_a_busy_out_is_refused(sim_capture, tmp_path, reference, monkeypatch):
    out, cache = tmp_path / "out", tmp_path / "cache"
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(cache))
    first = Run(sim_capture, out, cache, stop_at="stage:align")
    first.wait_for(r"stopped at stage:align \(")
    assert first.stopped()
    for extra in ([], ["--overwrite"]):
        rc, err = cli(
            ["run", str(PIPELINE), "--capture", str(sim_capture), "--out", str(out), *extra]
        )
        assert rc == 2, err
        assert err.strip().splitlines() == [
            f"difftex: error: {out}: another difftex run (pid {first.proc.pid}) is writing to "
            f"this output directory; wait for it to finish or choose another --out"
        ]
    assert not (out / "report.json").exists()
    first.proc.send_signal(signal.SIGCONT)
    rc, err, _ = first.finish()
    assert rc == 0, err
    assert outputs(out) == outputs(reference)
    assert not (out / LOCK).exists()
    rc, err = cli(["run", str(PIPELINE), "--capture", str(sim_capture), "--out", str(out)])
    assert rc == 2 and "holds a previous run" in err


def test_two_runs_started_together_into_one_out(sim_capture, tmp_path, reference):
    """Whatever the interleaving, exactly one of them writes OUT and it is a correct run."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    runs = [Run(sim_capture, out, cache) for _ in range(2)]
    results = [run.finish() for run in runs]
    codes = sorted(rc for rc, _, _ in results)
    assert codes == [0, 2], results
    loser = next(err for rc, err, _ in results if rc == 2)
    assert "another difftex run" in loser or "holds a previous run" in loser, loser
    assert outputs(out) == outputs(reference)


def test_a_killed_runs_lock_is_taken_over_but_a_live_one_is_not(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(f"{dead.pid} {socket.gethostname()}\n")
    first = OutputDir(out)
    first.claim()
    assert (out / LOCK).read_text().split()[0] == str(os.getpid())
    with pytest.raises(Exception, match=rf"another difftex run \(pid {os.getpid()}\)"):
        OutputDir(out).claim()  # a second claimant, even in the same process
    first.release()
    assert not (out / LOCK).exists()
    again = OutputDir(out)
    again.claim()
    again.release()


def test_runs_sharing_a_cache_are_each_correct(sim_capture, tmp_path, reference):
    """Three runs on a cold shared cache at once, then one on the warm cache: all four give
    the reference bytes, the last from the cache alone, and no temporary entry is left."""
    cache = tmp_path / "cache"
    runs = [Run(sim_capture, tmp_path / f"out{i}", cache) for i in range(3)]
    for run in runs:
        rc, err, _ = run.finish()
        assert rc == 0, err
    expected = json.loads((reference / "report.json").read_text())
    for i in range(3):
        assert outputs(tmp_path / f"out{i}") == outputs(reference)
        report = json.loads((tmp_path / f"out{i}" / "report.json").read_text())
        assert without_timings(report) == without_timings(expected)
    rc, err, _ = Run(sim_capture, tmp_path / "warm", cache).finish()
    assert rc == 0, err
    report = json.loads((tmp_path / "warm" / "report.json").read_text())
    assert all(stage["cached"] for stage in report["stages"])
    assert outputs(tmp_path / "warm") == outputs(reference)
    entries = [p for p in (cache / "stages").glob("*/*")]
    assert len(entries) == len(report["stages"])
    assert not [p for p in entries if p.name.startswith(".")]
    for entry in entries:
        meta = json.loads((entry / "entry.json").read_text())
        for info in meta["outputs"].values():
            if info["arrays"]:
                digest = hashlib.sha256((entry / info["arrays"]).read_bytes()).hexdigest()
                assert digest == info["sha256"]


def test_concurrent_stores_of_one_key_leave_one_whole_entry(tmp_path):
    """Eight threads store and load the same key at once: every load that finds the entry
    gets the whole value; exactly one entry remains, and no temporary folder."""
    pixels = np.random.default_rng(0).random((120, 160, 3), dtype=np.float32)
    value = Image(pixels=pixels, valid=pixels[..., 0] > 0.5, info={"note": "x" * 1000})
    key = hashlib.sha256(b"one key").hexdigest()
    barrier = threading.Barrier(8)
    seen, failures = [], []

    def worker():
        cache = StageCache(tmp_path)
        barrier.wait()
        try:
            for _ in range(20):
                cache.store(key, {"diffuse": value}, {"record": {"n": 1}})
                got = cache.load(key, {"diffuse": Image})
                if got is not None:
                    seen.append(got[0]["diffuse"])
        except Exception as exc:  # pragma: no cover - reported below
            failures.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not failures
    assert seen and all(
        np.array_equal(image.pixels, pixels) and np.array_equal(image.valid, value.valid)
        for image in seen
    )
    entries = list((tmp_path / "stages").glob("*/*"))
    assert [p.name for p in entries] == [key]
    assert np.all([not p.name.startswith(".") for p in (tmp_path / "stages").rglob("*")])
