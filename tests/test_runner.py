"""The runner: order, seeds, cache reuse and invalidation, atomic and unmixed outputs."""

from __future__ import annotations

import json
import os

import cv2
import framework_stages as fs
import numpy as np
import pytest
from helpers import write_capture

from difftex.capture import open_capture
from difftex.errors import OutputError
from difftex.outdir import LOCK
from difftex.pipeline import load_pipeline
from difftex.registry import Registry
from difftex.runner import InternalError, run_pipeline

PIPE = """\
difftex_pipeline: 1
name: t
seed: 3
stages:
  - id: pick
    use: test.pick
    with: {count: 3}
  - id: mean
    use: test.mean
  - id: noise
    use: test.noise
  - id: mask
    use: test.threshold
"""


@pytest.fixture
def registry():
    r = Registry()
    for cls in fs.ALL:
        r.add(cls, "tests")
    return r


@pytest.fixture
def setup(tmp_path, registry):
    cap = open_capture(write_capture(tmp_path / "cap", n_frames=5))
    pipe_path = tmp_path / "p.yaml"
    pipe_path.write_text(PIPE)
    fs.CALLS.clear()

    def run(out="out", overrides=(), text=None, **kw):
        if text is not None:
            pipe_path.write_text(text)
        p = load_pipeline(pipe_path, registry, overrides)
        kw.setdefault("cache_dir", tmp_path / "cache")
        return run_pipeline(p, cap, tmp_path / out, **kw)

    return run, cap, tmp_path


def test_run_writes_report_and_diffuse(setup):
    run, cap, tmp = setup
    report = run()
    assert report["difftex_report"] == 1 and report["seed"] == 3
    assert [s["id"] for s in report["stages"]] == ["pick", "mean", "noise", "mask"]
    assert report["frames"]["selected"] == [0, 1, 2]
    assert report["frames"]["dropped"] == {"3": "not selected", "4": "not selected"}
    on_disk = json.loads((tmp / "out" / "report.json").read_text())
    assert on_disk["stages"][3]["record"]["fraction"] == report["stages"][3]["record"]["fraction"]
    diffuse = cv2.imread(str(tmp / "out" / "diffuse.png"))
    mean = np.mean([cap.load(i) for i in range(3)], axis=0)
    # the noise stage adds sigma=0.01 noise: the written image is the mean within ~3 levels
    assert np.abs(diffuse.astype(float) / 255 - mean).mean() < 0.012
    assert (tmp / "out" / "debug" / "mean-first.png").exists()
    assert not any(p.name.startswith(".") for p in (tmp / "out").iterdir())


def test_same_seed_same_bytes_other_seed_differs(setup):
    run, _, tmp = setup
    run("a")
    run("b", use_cache=False)
    run("c", overrides=["seed=4"])
    a, b, c = ((tmp / d / "diffuse.png").read_bytes() for d in "abc")
    assert a == b
    assert a != c


def test_second_run_reuses_cache_and_changed_param_recomputes(setup):
    run, _, _ = setup
    run("a")
    assert fs.CALLS == {"test.pick": 1, "test.mean": 1, "test.noise": 1, "test.threshold": 1}
    second = run("b")
    assert fs.CALLS == {"test.pick": 1, "test.mean": 1, "test.noise": 1, "test.threshold": 1}
    assert all(s["cached"] for s in second["stages"])
    run("c", overrides=["mask.level=0.3"])  # only the last stage changes
    assert fs.CALLS["test.threshold"] == 2 and fs.CALLS["test.mean"] == 1
    run("d", overrides=["pick.count=2"])  # the first stage changes: all recompute
    assert fs.CALLS == {"test.pick": 2, "test.mean": 2, "test.noise": 2, "test.threshold": 3}


def test_swapping_a_stage_reuses_the_stages_before_it(setup):
    run, _, _ = setup
    run("a")
    run(
        "b",
        text=PIPE.replace("use: test.threshold", "use: test.threshold\n    with: {mode: below}"),
    )
    assert fs.CALLS["test.mean"] == 1 and fs.CALLS["test.threshold"] == 2


def test_corrupt_cache_entry_is_recomputed(setup):
    run, _, tmp = setup
    first = run("a")
    for npz in (tmp / "cache").rglob("*.npz"):
        data = bytearray(npz.read_bytes())
        data[len(data) // 2] ^= 0xFF
        npz.write_bytes(bytes(data))
    second = run("b")
    assert fs.CALLS["test.mean"] == 2
    assert (tmp / "a" / "diffuse.png").read_bytes() == (tmp / "b" / "diffuse.png").read_bytes()
    assert first["frames"] == second["frames"]


def test_no_cache_recomputes(setup):
    run, _, _ = setup
    run("a")
    run("b", use_cache=False)
    assert fs.CALLS["test.pick"] == 2


def test_previous_run_is_refused_unless_overwrite(setup):
    run, _, tmp = setup
    run("a")
    before = (tmp / "a" / "report.json").read_bytes()
    with pytest.raises(OutputError, match="previous run.*--overwrite"):
        run("a")
    assert (tmp / "a" / "report.json").read_bytes() == before
    run("a", overwrite=True, overrides=["seed=9"])
    assert json.loads((tmp / "a" / "report.json").read_text())["seed"] == 9


def test_foreign_files_are_never_overwritten(setup):
    run, _, tmp = setup
    (tmp / "mine").mkdir()
    (tmp / "mine" / "texture.png").write_bytes(b"my own picture")
    (tmp / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError, match="did not write"):
        run("mine", overwrite=True)
    assert (tmp / "mine" / "texture.png").read_bytes() == b"my own picture"


def test_out_inside_the_capture_is_refused(setup):
    run, cap, tmp = setup
    with pytest.raises(OutputError, match="inside the capture"):
        run("cap/out")
    assert not (tmp / "cap" / "out").exists()


def test_a_live_lock_refuses_a_second_run(setup):
    run, _, tmp = setup
    out = tmp / "busy"
    out.mkdir()
    import socket

    (out / LOCK).write_text(f"{os.getppid()} {socket.gethostname()}\n")  # a live process
    with pytest.raises(OutputError, match="another difftex run"):
        run("busy")
    (out / LOCK).write_text(f"999999999 {socket.gethostname()}\n")  # a dead one
    run("busy")
    assert not (out / LOCK).exists() and (out / "report.json").exists()


def test_failed_run_leaves_no_partial_outputs(setup):
    run, _, tmp = setup
    text = PIPE + "  - id: bad\n    use: test.broken\n"
    with pytest.raises(InternalError):
        run("x", text=text)
    assert list((tmp / "x").iterdir()) == []


def test_broken_plugin_contract_is_internal_error(setup):
    run, _, _ = setup
    with pytest.raises(InternalError, match="output 'selection' is str"):
        run("y", text="difftex_pipeline: 1\nstages:\n  - use: test.broken\n")


def test_every_stage_s_code_is_read_before_the_first_stage_runs(setup, monkeypatch):
    """The cache key holds a digest of each stage's source files, read from disk. Read when a
    late stage starts, a file edited while the run goes on would file the result of the code
    the process runs (imported at the start) under the edited code's key: so every digest is
    taken before any stage runs."""
    import difftex.runner as runner_mod

    run, _, _ = setup
    events = []
    digest = runner_mod.code_digest
    monkeypatch.setattr(
        runner_mod, "code_digest", lambda cls: events.append(cls.name) or digest(cls)
    )
    original = fs.PickFrames.run
    monkeypatch.setattr(
        fs.PickFrames,
        "run",
        lambda self, ctx, capture: events.append("ran") or original(self, ctx, capture),
    )
    run()
    first_run = events.index("ran")
    assert {"test.pick", "test.mean", "test.noise", "test.threshold"} <= set(events[:first_run])
