"""The command line: exit codes, one-line errors, validate, plugins."""

from __future__ import annotations

import subprocess
import sys

import framework_stages as fs
import pytest
from helpers import write_capture

import difftex.registry as registry_module
from difftex.cli import main
from difftex.registry import Registry

PIPE = """\
difftex_pipeline: 1
name: cli
stages:
  - id: pick
    use: test.pick
  - id: mean
    use: test.mean
"""


@pytest.fixture
def test_registry(monkeypatch):
    r = Registry()
    for cls in fs.ALL:
        r.add(cls, "tests")
    monkeypatch.setattr(registry_module, "_DEFAULT", r)
    return r


def test_run_validate_and_errors_in_process(tmp_path, capsys, test_registry, monkeypatch):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    cap = write_capture(tmp_path / "cap")
    pipe = tmp_path / "p.yaml"
    pipe.write_text(PIPE)
    assert main(["validate", str(pipe)]) == 0
    assert "valid pipeline" in capsys.readouterr().out
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "report.json").exists()
    # the same OUT again: refused, exit 2, one line naming OUT and the fix
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / "o")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and str(tmp_path / "o") in err[0] and "--overwrite" in err[0]
    assert (
        main(
            [
                "run",
                str(pipe),
                "--capture",
                str(cap),
                "--out",
                str(tmp_path / "o"),
                "--set",
                "pick.count=x",
            ]
        )
        == 2
    )
    assert "pick.count must be an integer" in capsys.readouterr().err
    assert main(["run", str(pipe), "--capture", str(tmp_path / "nope")]) == 2
    assert "capture directory not found" in capsys.readouterr().err
    pipe.write_text(PIPE.replace("test.mean", "test.maen"))
    assert main(["validate", str(pipe)]) == 2
    line = capsys.readouterr().err.strip()
    assert f"{pipe}:7:10" in line and "did you mean 'test.mean'" in line


def test_internal_error_is_exit_1(tmp_path, capsys, test_registry, monkeypatch):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    cap = write_capture(tmp_path / "cap")
    pipe = tmp_path / "p.yaml"
    pipe.write_text("difftex_pipeline: 1\nstages:\n  - use: test.broken\n")
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / "o")]) == 1
    assert "internal error" in capsys.readouterr().err


def test_validate_refuses_unknown_documents(tmp_path, capsys):
    f = tmp_path / "x.yaml"
    f.write_text("hello: 1\n")
    assert main(["validate", str(f)]) == 2
    assert "not a difftex file" in capsys.readouterr().err
    assert main(["validate", str(tmp_path / "missing.yaml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_console_script_help_and_plugins():
    out = subprocess.run(
        [sys.executable, "-m", "difftex", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "run" in out.stdout and "validate" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "difftex", "run", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--overwrite" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "difftex", "plugins"], capture_output=True, text=True
    )
    assert out.returncode == 0
