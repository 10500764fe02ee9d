"""The run output directory never loses the user's data (issue 16, round two).

Only files a difftex run recorded (report.json's ``outputs``, or the commit journal of a run
killed while moving its files in) are ever removed, only once the new run is staged, and
anything else in OUT (a user's file, an edited file, a folder where a file belongs, a
hand-written report.json, a foreign staging folder) is refused with exit 2 before anything is
touched. Pipeline names are plain labels. Failures to write (no space, too long a name,
stdout on /dev/full) are exit 2 with one line, never exit 1.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import framework_stages as fs
import pytest
from helpers import write_capture

import difftex.outdir as outdir_module
import difftex.registry as registry_module
from difftex.cli import main
from difftex.outdir import JOURNAL, LOCK, MANIFEST_KEY, STAGING
from difftex.registry import Registry

REPO = Path(__file__).resolve().parent.parent
PIPE = """\
difftex_pipeline: 1
name: safety
stages:
  - id: pick
    use: test.pick
  - id: mean
    use: test.mean
"""
RUN_OUTPUTS = ["debug/mean-first.png", "diffuse.png", "report.html", "report.json"]


@pytest.fixture
def env(tmp_path, monkeypatch, capsys):
    """A tiny capture, a two-stage pipeline of test stages, and ``cli(out, *extra)``: the
    in-process command line, returning (exit status, error lines)."""
    r = Registry()
    for cls in fs.ALL:
        r.add(cls, "tests")
    monkeypatch.setattr(registry_module, "_DEFAULT", r)
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    cap = write_capture(tmp_path / "cap")
    pipe = tmp_path / "p.yaml"
    pipe.write_text(PIPE)

    def cli(out, *extra, pipeline=pipe):
        argv = ["run", str(pipeline), "--capture", str(cap), *extra]
        if out is not None:
            argv += ["--out", str(out)]
        capsys.readouterr()
        rc = main(argv)
        err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
        return rc, err

    return cli, tmp_path


def tree(root: Path) -> dict[str, object]:
    """Every entry under ``root``: file bytes, link targets, folders (the lock file aside)."""
    found: dict[str, object] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            if rel == LOCK:
                continue
            if path.is_symlink():
                found[rel] = ("link", os.readlink(path))
            elif path.is_dir():
                found[rel] = "dir"
            else:
                found[rel] = path.read_bytes()
    return found


def files(root: Path) -> list[str]:
    return sorted(k for k, v in tree(root).items() if v != "dir")


def assert_one_line_refusal(rc, err, *words):
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("difftex: error: "), err
    for word in words:
        assert word in err[0], (word, err[0])


# ------------------------------------------------------------------ nothing difftex did not write


def test_a_foreign_staging_folder_is_never_removed(env):
    cli, tmp = env
    out = tmp / "X"
    (out / STAGING).mkdir(parents=True)
    (out / STAGING / "p.txt").write_text("p\n")
    for extra in ([], ["--overwrite"]):
        rc, err = cli(out, *extra)
        assert_one_line_refusal(rc, err, STAGING, "p.txt")
        assert tree(out) == {STAGING: "dir", f"{STAGING}/p.txt": b"p\n"}


def test_a_killed_runs_staging_folder_is_cleared(env):
    """What a run killed before its commit leaves (outputs, a picture, a temporary file) is
    difftex's and is removed by the next run."""
    cli, tmp = env
    out = tmp / "X"
    (out / STAGING / "debug").mkdir(parents=True)
    for rel in (
        "diffuse.png",
        "report.json",
        "debug/mean-first.png",
        "debug/.mean-first.png.x1y2.tmp",
    ):
        (out / STAGING / rel).write_bytes(b"partial")
    rc, err = cli(out)
    assert rc == 0, err
    assert files(out) == RUN_OUTPUTS


@pytest.mark.parametrize("report", [None, {"difftex_report": 1}])
def test_overwrite_never_removes_an_unrecorded_debug_tree(env, report):
    """OUT with someone's debug/ folder and no report.json, or a hand-written report.json
    without a record of the files: not a difftex run, so refused, and nothing is touched."""
    cli, tmp = env
    out = tmp / "X"
    (out / "debug" / "src").mkdir(parents=True)
    (out / "debug" / "my_notes.txt").write_text("notes\n")
    (out / "debug" / "src" / "main.c").write_text("int main(void) { return 0; }\n")
    (out / "debug" / "keep.txt").write_text("keep\n")
    if report is not None:
        (out / "report.json").write_text(json.dumps(report))
    before = tree(out)
    rc, err = cli(out, "--overwrite")
    assert_one_line_refusal(rc, err, "report.json" if report else "no record")
    assert tree(out) == before


def previous_run(cli, out: Path) -> dict[str, object]:
    rc, err = cli(out)
    assert rc == 0, err
    assert files(out) == RUN_OUTPUTS
    return tree(out)


def test_the_report_records_every_file_the_run_wrote(env):
    cli, tmp = env
    out = tmp / "X"
    previous_run(cli, out)
    record = json.loads((out / "report.json").read_text())[MANIFEST_KEY]
    assert sorted(record) == [f for f in RUN_OUTPUTS if f != "report.json"]
    for rel, entry in record.items():
        data = (out / rel).read_bytes()
        assert entry == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


@pytest.mark.parametrize("change", ["added", "edited"])
def test_overwrite_refuses_a_file_added_or_edited_in_a_run(env, change):
    cli, tmp = env
    out = tmp / "X"
    previous_run(cli, out)
    if change == "added":
        (out / "debug" / "my_notes.txt").write_text("mine\n")
        name = "debug/my_notes.txt"
    else:
        (out / "diffuse.png").write_bytes(b"retouched by hand")
        name = "diffuse.png"
    before = tree(out)
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    assert_one_line_refusal(
        rc,
        err,
        name,
        "not written by difftex" if change == "added" else "changed since difftex wrote it",
    )
    assert tree(out) == before


def _folder(path: Path):
    path.unlink()
    path.mkdir()
    (path / "inside.txt").write_text("mine\n")


def _file(path: Path):
    for sub in sorted(path.rglob("*"), reverse=True):
        sub.unlink()
    path.rmdir()
    path.write_text("a file named debug\n")


def _link(path: Path):
    _file(path)
    path.unlink()
    (path.parent / "elsewhere").mkdir()
    path.symlink_to(path.parent / "elsewhere")


@pytest.mark.parametrize(
    "name, make",
    [("report.json", _folder), ("diffuse.png", _folder), ("debug", _file), ("debug", _link)],
)
def test_an_unexpected_kind_of_file_is_refused_before_anything_is_touched(env, name, make):
    cli, tmp = env
    out = tmp / "X"
    previous_run(cli, out)
    make(out / name)
    before = tree(out)
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    assert_one_line_refusal(rc, err, name)
    assert tree(out) == before


def test_overwrite_replaces_exactly_the_recorded_files(env):
    cli, tmp = env
    out = tmp / "X"
    first = previous_run(cli, out)
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    assert rc == 0, err
    assert files(out) == RUN_OUTPUTS and not (out / JOURNAL).exists()
    assert json.loads((out / "report.json").read_text())["seed"] == 5
    assert tree(out)["report.json"] != first["report.json"]
    # without debug pictures the previous run's (recorded, unchanged) debug/ goes, folder too
    rc, err = cli(out, "--overwrite", "--no-debug")
    assert rc == 0, err
    assert files(out) == ["diffuse.png", "report.html", "report.json"]
    assert not (out / "debug").exists()


# ------------------------------------------------------------------ pipeline names


BAD_NAMES = {
    "relative": "../../escaped_rel",
    "absolute": "/tmp/escaped_abs",
    "dot": ".",
    "dotdot": "..",
    "nul": "a\\0b",
    "long": "n" * 300,
    "slash": "a/b",
}


@pytest.mark.parametrize("case", list(BAD_NAMES))
def test_a_pipeline_name_must_be_a_plain_label(env, case, monkeypatch, capsys):
    cli, tmp = env
    pipe = tmp / "named.yaml"
    pipe.write_text(PIPE.replace("name: safety", f'name: "{BAD_NAMES[case]}"'))
    capsys.readouterr()
    assert main(["validate", str(pipe)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{pipe}:2:7" in err[0] and "plain label" in err[0], err
    work = tmp / "work" / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    rc, err = cli(None, pipeline=pipe)  # without --out: runs/<name>-<time> under the cwd
    assert_one_line_refusal(rc, err, f"{pipe}:2:7")
    assert not list((tmp / "work").rglob("*escaped*")) and not (work / "runs").exists()


def test_a_file_stem_that_is_no_label_gives_a_label(env, monkeypatch):
    cli, tmp = env
    pipe = tmp / "my pipeline (v2).yaml"
    pipe.write_text(PIPE.replace("name: safety\n", ""))
    monkeypatch.chdir(tmp)
    rc, err = cli(None, pipeline=pipe)
    assert rc == 0, err
    [run] = list((tmp / "runs").iterdir())
    assert run.name.startswith("my_pipeline__v2_-")
    assert json.loads((run / "report.json").read_text())["pipeline_name"] == "my_pipeline__v2_"


# ------------------------------------------------------------------ exit 2, not 1


def test_an_out_name_longer_than_name_max_is_exit_2(env):
    cli, tmp = env
    rc, err = cli(tmp / ("o" * 300))
    assert_one_line_refusal(rc, err, "name too long")


def test_a_staging_path_that_is_a_file_is_exit_2(env):
    cli, tmp = env
    out = tmp / "X"
    out.mkdir()
    (out / STAGING).write_text("root's\n")
    rc, err = cli(out, "--overwrite")
    assert_one_line_refusal(rc, err, STAGING)
    assert (out / STAGING).read_text() == "root's\n"


def test_a_stale_staging_that_cannot_be_removed_is_exit_2(env, monkeypatch):
    """A killed run's staging folder that this user cannot remove (root's): one line naming it,
    and nothing else removed."""
    cli, tmp = env
    out = tmp / "X"
    (out / STAGING).mkdir(parents=True)
    (out / STAGING / "diffuse.png").write_bytes(b"partial")

    def denied(root, *_):
        raise PermissionError(errno.EACCES, "Permission denied", str(root / "diffuse.png"))

    monkeypatch.setattr(outdir_module, "_remove_checked", denied)
    rc, err = cli(out)
    assert_one_line_refusal(rc, err, "Permission denied", f"{STAGING}/diffuse.png")
    assert tree(out) == {STAGING: "dir", f"{STAGING}/diffuse.png": b"partial"}


@pytest.mark.parametrize("fail_on", ["diffuse.png", "report.json", JOURNAL])
def test_no_space_keeps_the_previous_run_complete(env, monkeypatch, fail_on):
    """ENOSPC while staging a picture, the report, or the commit journal: exit 2, and the
    previous run in OUT is exactly as it was."""
    cli, tmp = env
    out = tmp / "X"
    before = previous_run(cli, out)
    real = outdir_module.write_atomic

    def full(path, data):
        if Path(path).name == fail_on:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(outdir_module, "write_atomic", full)
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    assert_one_line_refusal(rc, err, "No space left on device", fail_on)
    assert tree(out) == before


def test_a_commit_cut_short_is_replaced_by_the_next_overwrite(env, monkeypatch):
    """A failure while the files move in (here the second rename) leaves an incomplete run
    whose journal lists its files: refused without --overwrite, replaced with it."""
    cli, tmp = env
    out = tmp / "X"
    previous_run(cli, out)
    real, calls = os.replace, []

    def second_fails(src, dst):
        if STAGING in str(src) and STAGING not in str(dst):  # a move into OUT, not a write
            calls.append(dst)
        if len(calls) == 2 and calls[-1] == dst:
            raise OSError(errno.EIO, "Input/output error", str(dst))
        real(src, dst)

    monkeypatch.setattr(outdir_module.os, "replace", second_fails)
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    monkeypatch.setattr(outdir_module.os, "replace", real)
    assert_one_line_refusal(rc, err, "Input/output error")
    assert not (out / "report.json").exists() and (out / JOURNAL).exists()
    rc, err = cli(out, "--set", "seed=5")
    assert_one_line_refusal(rc, err, "incomplete run", "--overwrite")
    rc, err = cli(out, "--overwrite", "--set", "seed=5")
    assert rc == 0, err
    assert files(out) == RUN_OUTPUTS
    assert json.loads((out / "report.json").read_text())["seed"] == 5


class FullStdout:
    """A standard output on a full disk."""

    def write(self, text):
        raise OSError(errno.ENOSPC, "No space left on device")

    def flush(self):
        pass


def test_run_with_stdout_on_a_full_disk_is_exit_2(env, monkeypatch, capsys):
    cli, tmp = env
    monkeypatch.setattr(sys, "stdout", FullStdout())
    rc, err = cli(tmp / "X")
    assert_one_line_refusal(rc, err, "<stdout>", "No space left on device")
    assert files(tmp / "X") == RUN_OUTPUTS  # the run itself is complete


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("argv", [["plugins"], ["validate", "pipelines/default.yaml"]])
def test_stdout_on_dev_full_is_exit_2_without_a_traceback(argv):
    with open("/dev/full", "w") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "difftex", *argv],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
            timeout=120,
        )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert lines == [lines[0]] and lines[0].startswith("difftex: error: <stdout>"), lines


# ------------------------------------------------------------------ debug pictures from the cache


def test_a_cached_rerun_writes_the_same_debug_pictures(env):
    cli, tmp = env
    first, second = tmp / "A", tmp / "B"
    assert cli(first)[0] == 0
    assert cli(second)[0] == 0
    report = json.loads((second / "report.json").read_text())
    assert all(stage["cached"] for stage in report["stages"])
    pictures = {k: v for k, v in tree(first).items() if k.startswith("debug/")}
    assert (
        pictures and {k: v for k, v in tree(second).items() if k.startswith("debug/")} == pictures
    )


def test_a_cache_filled_without_debug_still_gives_debug_pictures(env):
    """Entries stored by a --no-debug run have no pictures: the stages run again (same
    outputs) to draw them, once; the next run takes everything from the cache."""
    cli, tmp = env
    assert cli(tmp / "A", "--no-debug")[0] == 0
    assert cli(tmp / "B")[0] == 0
    assert files(tmp / "B") == RUN_OUTPUTS
    cached = {
        s["id"]: s["cached"] for s in json.loads((tmp / "B" / "report.json").read_text())["stages"]
    }
    assert cached == {"pick": False, "mean": False}, cached
    assert (tmp / "A" / "diffuse.png").read_bytes() == (tmp / "B" / "diffuse.png").read_bytes()
    assert cli(tmp / "C")[0] == 0
    report = json.loads((tmp / "C" / "report.json").read_text())
    assert all(s["cached"] for s in report["stages"]) and files(tmp / "C") == RUN_OUTPUTS
    assert (tmp / "C" / "debug" / "mean-first.png").read_bytes() == (
        tmp / "B" / "debug" / "mean-first.png"
    ).read_bytes()


@pytest.mark.slow
def test_default_pipeline_cached_rerun_keeps_its_debug_pictures(sim_capture, tmp_path):
    """The issue's case on the real stages: every stage from the cache, same debug/."""
    env = {**os.environ, "DIFFTEX_CACHE_DIR": str(tmp_path / "cache")}
    outs = [tmp_path / "first", tmp_path / "again"]
    for out in outs:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "difftex",
                "-q",
                "run",
                str(REPO / "pipelines" / "default.yaml"),
                "--capture",
                str(sim_capture),
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr
    report = json.loads((outs[1] / "report.json").read_text())
    assert all(stage["cached"] for stage in report["stages"]), report["stages"]
    first = {k: v for k, v in tree(outs[0]).items() if k.startswith("debug/")}
    assert len(first) >= 3
    assert {k: v for k, v in tree(outs[1]).items() if k.startswith("debug/")} == first
