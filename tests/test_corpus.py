"""Replays the fixed fuzz corpus, ``tests/corpus/*.yaml`` (issue 16, "Reliability, round two").

Each case (format: tests/corpus/README.md) runs in a fresh sandbox (``fuzz_support.Sandbox``),
in-process through :func:`difftex.cli.main` or, where it could hang or blow up memory, in a
fresh process with a 30 s timeout whose peak RSS is read from ``wait4``. Checked: the exit code
(0 or 2, never 1), for 2 one ``difftex: error:`` line (the last) holding the case's message,
no traceback, every file that was in the sandbox still there byte-identical (nothing of the
user's deleted or changed), nothing new outside OUT and, for a refusal, no new file in OUT;
a refusal within 10 s and, in a subprocess, under 1 GB peak RSS. Counts go into
``fuzz_support.CASES`` (families ``corpus:<family>``) for the summary line.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import fuzz_support as fz
import pytest
import yaml

CORPUS = Path(__file__).resolve().parent / "corpus"
REPO = fz.REPO
HANG_S = 10.0  # a refusal takes at most this long
TIMEOUT_S = 30.0  # a subprocess is killed after this
MAX_RSS_MB = 1024.0  # peak RSS of a refusing (or cache-missing) subprocess
KILL_RSS_MB = 3072.0  # a subprocess past this is killed at once (the shared machine)
MARKERS = {"@HUGE@": "9" * 400, "@A300@": "a" * 300, "@NUL@": "\0", "@FIELD@": "2" * 200_000}
PEAKS = fz.PEAKS  # case id -> peak RSS (MB) of the subprocess cases


def load_corpus() -> list[tuple[str, dict]]:
    cases = []
    for path in sorted(CORPUS.glob("*.yaml")):
        doc = yaml.safe_load(path.read_text())
        ids = [c["id"] for c in doc["cases"]]
        assert len(ids) == len(set(ids)), f"{path.name}: duplicate case ids"
        cases += [(doc["family"], case) for case in doc["cases"]]
    return cases


CASES_FIXED = load_corpus()


# --------------------------------------------------------------------------- sandbox


def expand(text: str, marks: dict[str, str]) -> str:
    for key, value in marks.items():
        text = text.replace(key, value)
    return text


def snapshot(root: Path, skip: tuple[Path, ...]) -> dict[str, tuple]:
    """Every entry under ``root`` but ``skip``: (kind, content digest / link target)."""
    seen = {}
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = [d for d in dirnames if here / d not in skip]
        for name in dirnames + filenames:
            path = here / name
            rel = str(path.relative_to(root))
            if path.is_symlink():
                seen[rel] = ("link", os.readlink(path))
            elif path.is_dir():
                seen[rel] = ("dir",)
            elif path.is_file():
                seen[rel] = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                seen[rel] = ("special", path.lstat().st_mode)
    return seen


@pytest.fixture(scope="module")
def populated_cache(tmp_path_factory):
    """The stage cache of one run of the tiny pipeline on the tiny capture."""
    root = tmp_path_factory.mktemp("corpus-cache")
    box = fz.Sandbox(root / "box")
    cache = root / "cache"
    with env_and_cwd({"DIFFTEX_CACHE_DIR": str(cache)}, box.root / "cwd"):
        rc, _, err = fz.invoke(box.run_argv(box.fresh_out(), "--no-debug"))
    assert rc == 0, err
    return cache


@contextlib.contextmanager
def env_and_cwd(env: dict[str, str], cwd: Path):
    saved = {k: os.environ.get(k) for k in env}
    old_cwd = os.getcwd()
    os.environ.update(env)
    os.chdir(cwd)
    try:
        yield
    finally:
        os.chdir(old_cwd)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def set_param(src: Path, stage: str, param: str, value: str) -> str:
    doc = yaml.safe_load(src.read_text())
    for entry in doc["stages"]:
        if entry["id"] == stage:
            entry.setdefault("with", {})[param] = "__VALUE__"
            break
    else:
        raise AssertionError(f"{src.name} has no stage {stage!r}")
    return re.sub(r"'?__VALUE__'?", value, yaml.safe_dump(doc, sort_keys=False))


def apply_setup(box: fz.Sandbox, steps: list[dict], marks: dict[str, str], cache: Path | None):
    root = box.root
    for step in steps:
        if "replace" in step:
            path = root / step["replace"]
            text, old = path.read_text(), expand(step["old"], marks)
            assert old in text, (step, text[:300])
            path.write_text(text.replace(old, expand(step["new"], marks), 1))
        elif "append" in step:
            path = root / step["append"]
            path.write_text(path.read_text() + expand(step["text"], marks))
        elif "write" in step:
            path = root / step["write"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(expand(step["text"], marks))
        elif "write_from" in step:
            text = (root / step["write_from"]).read_text()
            if "old" in step:
                old = expand(step["old"], marks)
                assert old in text, step
                text = text.replace(old, expand(step["new"], marks), 1)
            (root / step["to"]).write_text(text)
        elif "set_param" in step:
            (root / step["set_param"]).write_text(
                set_param(root / step["from"], step["stage"], step["param"], step["value"])
            )
        elif "mkdir" in step:
            (root / step["mkdir"]).mkdir(parents=True, exist_ok=True)
        elif "mkfifo" in step:
            os.mkfifo(root / step["mkfifo"])
        elif "symlink" in step:
            path = root / step["symlink"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.symlink_to(expand(step["target"], marks))
        elif "truth" in step:
            truth = box.cap / "ground_truth"
            truth.mkdir()
            for name in ("diffuse_reference.png", "diffuse_texture.png"):
                shutil.copy(box.cap / "frames" / "0000.png", truth / name)
            (truth / "truth.yaml").write_text(yaml.safe_dump(fz.tiny_truth(box)))
        elif "photos" in step:
            photos = root / step["photos"]
            photos.mkdir(parents=True)
            for i in range(3):
                shutil.copy(box.cap / "frames" / f"{i:04d}.png", photos / f"IMG_{i}.png")
        elif "cache" in step:
            assert cache is not None
            shutil.rmtree(box.cache, ignore_errors=True)
            shutil.copytree(cache, box.cache, symlinks=True)
        elif "cache_file" in step:
            victims = [
                p
                for p in box.cache.rglob("*")
                if p.is_file()
                and (p.name == step["cache_file"] or p.suffix == "." + step["cache_file"])
            ]
            assert victims, step
            for path in victims:
                path.unlink()
                if step["becomes"] == "fifo":
                    os.mkfifo(path)
                elif step["becomes"] == "devzero":
                    path.symlink_to("/dev/zero")
                else:
                    path.mkdir()
        else:
            raise AssertionError(f"unknown setup step {step}")


# --------------------------------------------------------------------------- running


def run_inprocess(argv, env, cwd) -> tuple[int, str, str, float, None]:
    with env_and_cwd(env, cwd):
        start = time.monotonic()
        rc, out, err = fz.invoke(argv)
        return rc, out, err, time.monotonic() - start, None


def run_subprocess(argv, env, cwd) -> tuple[int | None, str, str, float, float]:
    """``difftex -q ARGV`` in a fresh process: exit status (None: killed), stdout, stderr,
    wall time and peak RSS (MB, from wait4's rusage of that process)."""
    import subprocess

    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "difftex", "-q", *argv],
            cwd=cwd,
            env={**os.environ, **env},
            stdout=out,
            stderr=err,
            start_new_session=True,
        )
        killed = None
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            elapsed = time.monotonic() - start
            try:
                rss_kb = int(
                    next(
                        line
                        for line in open(f"/proc/{proc.pid}/status")
                        if line.startswith("VmRSS:")
                    ).split()[1]
                )
            except (OSError, StopIteration, ValueError):
                rss_kb = 0
            if elapsed > TIMEOUT_S or rss_kb > KILL_RSS_MB * 1024:
                killed = "timeout" if elapsed > TIMEOUT_S else "memory"
                os.killpg(proc.pid, signal.SIGKILL)
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.02)
        wall = time.monotonic() - start
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        out.seek(0)
        err.seek(0)
        stderr = err.read().decode("utf-8", "replace")
        if killed:
            stderr += f"\n[killed: {killed} after {wall:.1f} s]"
        return (
            None if killed else proc.returncode,
            out.read().decode("utf-8", "replace"),
            stderr,
            wall,
            usage.ru_maxrss / 1024,
        )


def replay(family: str, case: dict, tmp: Path, cache: Path | None, sim: Path | None) -> dict:
    """Run one case and check it; returns what happened (for the report)."""
    box = fz.Sandbox(tmp)
    shutil.copy(REPO / "pipelines" / "best.yaml", box.root / "pipelines")
    marks = {
        "@ROOT@": str(box.root),
        "@CAP@": str(box.cap),
        "@PIPES@": str(box.root / "pipelines"),
        "@WORK@": str(box.root / "work"),
        "@OUT@": str(box.outs / "X"),
        "@OUTS@": str(box.outs),
        "@SIM@": str(sim),
        **MARKERS,
    }
    apply_setup(box, case.get("setup", []), marks, cache)
    argv = [expand(str(a), marks) for a in case["argv"]]
    env = {
        "DIFFTEX_CACHE_DIR": str(box.cache),
        **{k: expand(str(v), marks) for k, v in (case.get("env") or {}).items()},
    }
    out = Path(expand(case["out"], marks)) if case.get("out") else None
    escaped = sorted(Path(tempfile.gettempdir()).glob("escaped_*"))
    before = snapshot(box.root, (box.cache,))
    runner = run_subprocess if case.get("subprocess") else run_inprocess
    rc, stdout, stderr, wall, peak = runner(argv, env, box.root / "cwd")
    fz.CASES[f"corpus:{family}"] += 1
    after = snapshot(box.root, (box.cache,))
    detail = (
        f"[{family}/{case['id']}] difftex {' '.join(a[:80] for a in argv)}\n"
        f"exit {rc}, {wall:.1f} s, peak {peak} MB\nstderr: {stderr[-1500:]}"
    )
    expected = case["exit"]
    assert rc == expected, detail
    assert "Traceback" not in stderr and "internal error" not in stderr, detail
    lost = {k: v for k, v in before.items() if after.get(k) != v}
    assert not lost, f"files changed or deleted: {sorted(lost)[:8]}\n{detail}"
    new = sorted(set(after) - set(before))
    out_rel = str(out.relative_to(box.root)) if out is not None else None
    outside = [
        p for p in new if out_rel is None or not (p == out_rel or p.startswith(out_rel + os.sep))
    ]
    if rc == 0 and case["argv"][0] == "run" and out is None:  # runs/<name>-<time>/ in cwd
        outside = [p for p in outside if not p.startswith("cwd" + os.sep + "runs")]
    assert not outside, f"written outside OUT: {outside[:8]}\n{detail}"
    assert sorted(Path(tempfile.gettempdir()).glob("escaped_*")) == escaped, detail
    if rc == 2:
        lines = [line for line in stderr.splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("difftex: error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], detail
        assert "\n" not in errors[0] and len(errors[0]) < 2000 + 400, detail
        wanted = case.get("message") or []
        for word in [wanted] if isinstance(wanted, str) else wanted:
            assert expand(str(word), marks) in errors[0], f"{word!r} not in the message\n{detail}"
        made = [p for p in new if after[p][0] != "dir" and not p.endswith(".difftex-lock")]
        assert not made, f"a refusal left files: {made}\n{detail}"
        assert wall < HANG_S, f"a refusal took {wall:.1f} s\n{detail}"
    if peak is not None:
        PEAKS[f"{family}/{case['id']}"] = peak
        assert peak < MAX_RSS_MB, f"peak RSS {peak:.0f} MB\n{detail}"
    return {"rc": rc, "wall": wall, "peak": peak}


def _sim_capture(request):
    return request.getfixturevalue("sim_capture")


@pytest.mark.parametrize(
    "family, case",
    [
        pytest.param(
            fam,
            case,
            id=f"{fam}/{case['id']}",  # a "sim" case renders the studio capture
            marks=[pytest.mark.render] if case.get("capture") == "sim" else [],
        )
        for fam, case in CASES_FIXED
    ],
)
def test_corpus_case(family, case, tmp_path, request):
    steps = case.get("setup", [])
    cache = request.getfixturevalue("populated_cache") if any("cache" in s for s in steps) else None
    sim = _sim_capture(request) if case.get("capture") == "sim" else None
    replay(family, case, tmp_path, cache, sim)


def test_the_corpus_covers_every_family_the_issue_lists():
    families = {family for family, _ in CASES_FIXED}
    assert families == {
        "huge-numbers",
        "sensor",
        "names",
        "out-layouts",
        "environment",
        "import",
        "hangs",
        "cache",
    }
    assert len(CASES_FIXED) >= 100
    for _, case in CASES_FIXED:
        assert case["exit"] in (0, 2), case["id"]
        assert case["exit"] == 0 or case.get("message"), case["id"]
