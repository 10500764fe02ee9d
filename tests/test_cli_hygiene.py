"""CLI/API hygiene (issue 17): global flags after the subcommand, -q silences every subcommand,
one ``difftex:`` prefix per line, API errors name API arguments and CLI errors name flags."""

from __future__ import annotations

import argparse
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from types import SimpleNamespace

import cv2
import framework_stages as fs
import pytest
from helpers import textured_images, write_capture

import difftex
import difftex.cli as cli
import difftex.registry as registry_module
from difftex.api import api_wording
from difftex.cli import build_parser, main
from difftex.errors import OutputError, PipelineError
from difftex.registry import Registry

PIPE = """\
difftex_pipeline: 1
name: hygiene
stages:
  - id: pick
    use: test.pick
  - id: mean
    use: test.mean
"""
TINY_SCENE = [
    "--set",
    "camera.width=64",
    "--set",
    "camera.height=48",
    "--set",
    "trajectory.frames=2",
    "--set",
    "render.spp=1",
    "--set",
    "render.supersample=1",
]


@pytest.fixture
def test_registry(monkeypatch):
    r = Registry()
    for cls in fs.ALL:
        r.add(cls, "tests")
    monkeypatch.setattr(registry_module, "_DEFAULT", r)
    return r


@pytest.fixture
def work(tmp_path, monkeypatch, test_registry):
    """A pipeline of the test stages, a small capture and a private cache."""
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    pipe = tmp_path / "p.yaml"
    pipe.write_text(PIPE)
    return pipe, write_capture(tmp_path / "cap")


def quiet_variants(argv) -> list[list[str]]:
    """``-q`` before the subcommand, after it, and its long form at the very end; ``argv``: a
    list, or a function of the variant's index (for a distinct output folder each)."""
    make = argv if callable(argv) else lambda i: argv
    first, second, third = make(0), make(1), make(2)
    return [["-q", *first], [second[0], "-q", *second[1:]], [*third, "--quiet"]]


def photo_folder(root: Path, n: int = 3) -> Path:
    root.mkdir()
    for i, img in enumerate(textured_images(n)):
        cv2.imwrite(str(root / f"p{i}.png"), img)
    return root


# ------------------------------------------------------------------------- flags after


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {n}", s) for n, s in _subparsers(sub))


def test_every_subcommand_takes_the_global_flags_after_it(monkeypatch):
    """Built-in, contributed and nested subcommands (a fake entry point with its own
    subcommands stands in for any third-party one) accept -q/-v after their name."""

    def register(sub):
        p = sub.add_parser("fake", help="a contributed command")
        inner = p.add_subparsers(dest="fake_cmd")
        inner.add_parser("deep").set_defaults(func=lambda args: 0)

    real = metadata.entry_points

    def entry_points(group=None, **kw):
        found = list(real(group=group, **kw))
        if group == cli.COMMANDS_GROUP:
            found.append(SimpleNamespace(name="fake", dist=None, load=lambda: register))
        return found

    monkeypatch.setattr(cli.metadata, "entry_points", entry_points)
    parser = build_parser()
    names = dict(_subparsers(parser))
    assert {
        "run",
        "validate",
        "plugins",
        "simulate",
        "import",
        "bench",
        "fake",
        "fake deep",
    } <= set(names)
    for name, sub in names.items():
        strings = sub._option_string_actions
        assert {"-q", "--quiet", "-v", "--verbose"} <= set(strings), name
        assert strings["-q"].default is argparse.SUPPRESS, name
        assert "--version" not in strings, name  # --version stays global-only
    args = parser.parse_args(["fake", "deep", "-q"])
    assert args.quiet is True and args.verbose is False
    # given before, not reset by the subparser; given after, as good as before
    assert parser.parse_args(["-q", "run", "p.yaml"]).quiet is True
    assert parser.parse_args(["run", "p.yaml", "-q"]).quiet is True
    assert parser.parse_args(["run", "p.yaml"]).quiet is False
    assert parser.parse_args(["validate", "f", "-v"]).verbose is True
    assert parser.parse_args(["-v", "import", "x", "--out", "y", "-q"]).verbose is True


def fresh_python(code: str) -> str:
    """The standard output of ``code`` run in a new interpreter (which must exit 0): what a
    command imports is only visible in a process that has imported nothing yet."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_version_and_the_command_modules_load_no_heavy_module():
    """Issue 15: `difftex --version` loads no contributed command (the simulator's imports
    numpy and OpenCV), and the import and cache commands' modules import neither numpy nor the
    importer itself until they run."""
    code = (
        "import sys\n"
        "from difftex.cli import main\n"
        "import difftex.importer.cli, difftex.cache_cli\n"
        "try:\n"
        "    main(['-q', '--version'])\n"
        "except SystemExit as exc:\n"
        "    assert exc.code == 0, exc.code\n"
        "heavy = {'numpy', 'cv2', 'difftex.simulator', 'difftex.importer.photos'}\n"
        "print(sorted(heavy & set(sys.modules)))\n"
    )
    assert fresh_python(code) == f"difftex {difftex.__version__}\n[]\n"


def test_a_built_in_command_loads_no_contributed_command():
    """`difftex run --help` (or any built-in command) builds the parser without the
    contributed subcommands: the simulator's module is not imported; `difftex --help` still
    lists them."""
    code = (
        "import sys\n"
        "from difftex.cli import main\n"
        "try:\n"
        "    main(['-q', 'run', '--help'])\n"
        "except SystemExit as exc:\n"
        "    assert exc.code == 0, exc.code\n"
        "print(sorted(m for m in sys.modules if m.startswith('difftex.simulator')))\n"
    )
    out = fresh_python(code)
    assert out.startswith("usage: difftex run") and out.endswith("\n[]\n")
    listing = subprocess.run(
        [sys.executable, "-m", "difftex", "--help"], capture_output=True, text=True
    )
    assert listing.returncode == 0 and "simulate" in listing.stdout


# ------------------------------------------------------------------------- -q everywhere


def test_run_and_validate_quiet_before_and_after(work, tmp_path, capfd):
    pipe, cap = work
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / "o")]) == 0
    out, err = capfd.readouterr()
    assert out.startswith("difftex: wrote ") and "[2/2] mean" in err  # not quiet: both said
    for i, argv in enumerate(
        quiet_variants(
            lambda i: ["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / f"q{i}")]
        )
    ):
        assert main(argv) == 0, argv
        assert capfd.readouterr() == ("", ""), argv
        assert (tmp_path / f"q{i}" / "report.json").is_file()
    for argv in quiet_variants(["validate", str(pipe)]):
        assert main(argv) == 0
        assert capfd.readouterr() == ("", ""), argv
    # errors are always said, one line
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(tmp_path / "o"), "-q"]) == 2
    out, err = capfd.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and "--overwrite" in err


def test_plugins_lists_under_quiet(work, capfd):
    """The listing is what `plugins` is for: -q keeps it."""
    assert main(["plugins"]) == 0
    listing = capfd.readouterr()
    assert "test.pick" in listing.out
    for argv in quiet_variants(["plugins"]):
        assert main(argv) == 0
        assert capfd.readouterr() == listing, argv


def test_import_quiet_and_one_prefix(tmp_path, capfd):
    photos = photo_folder(tmp_path / "photos")
    assert main(["import", str(photos), "--out", str(tmp_path / "loud")]) == 0
    out, err = capfd.readouterr()
    lines = (out + err).splitlines()
    assert any(line.startswith("difftex: imported 3 frames") for line in lines), lines
    assert not any(line.startswith("difftex: difftex:") for line in lines), lines
    for i, argv in enumerate(
        quiet_variants(lambda i: ["import", str(photos), "--out", str(tmp_path / f"q{i}")])
    ):
        assert main(argv) == 0
        assert capfd.readouterr() == ("", ""), argv
        assert (tmp_path / f"q{i}" / "capture.yaml").is_file()


def test_simulate_quiet(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    # the first renders (its progress lines silenced too), the others reuse the render
    for i, argv in enumerate(
        quiet_variants(
            lambda i: ["simulate", "studio", "--out", str(tmp_path / f"q{i}"), *TINY_SCENE]
        )
    ):
        assert main(argv) == 0, argv
        assert capfd.readouterr() == ("", ""), argv
        assert (tmp_path / f"q{i}" / "capture.yaml").is_file()
    assert main(["simulate", "studio", "--out", str(tmp_path / "loud"), *TINY_SCENE]) == 0
    assert capfd.readouterr().out.startswith("difftex: wrote ")


def test_bench_quiet(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    root = Path(__file__).resolve().parents[1]
    suite = tmp_path / "s.yaml"
    suite.write_text(f"""difftex_suite: 1
name: hush
scene_set: {{camera.width: 64, camera.height: 48, trajectory.frames: 2, render.spp: 1,
            render.supersample: 1}}
scenes: [{root}/scenes/studio.yaml]
pipelines: [{root}/pipelines/fast.yaml]
workers: 1
""")
    for i, argv in enumerate(
        quiet_variants(lambda i: ["bench", str(suite), "--out", str(tmp_path / f"b{i}")])[:2]
    ):
        assert main(argv) == 0, argv
        assert capfd.readouterr() == ("", ""), argv
        assert (tmp_path / f"b{i}" / "results.json").is_file()
    # --compare's table is the data it exists to print
    results = [str(tmp_path / f"b{i}" / "results.json") for i in range(2)]
    assert main(["bench", "-q", "--compare", *results]) == 0
    assert capfd.readouterr().out.strip()


def test_cache_quiet_when_installed(tmp_path, monkeypatch, capfd):
    """`cache` (difftex/cache_cli.py, another entry point): clean says nothing under -q."""
    if "cache" not in dict(_subparsers(build_parser())):
        pytest.skip("the cache command is not installed (pip install -e . again)")
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    for argv in quiet_variants(["cache", "clean"]):
        assert main(argv) == 0, argv
        assert capfd.readouterr() == ("", ""), argv


def test_console_script_quiet_after_the_subcommand(tmp_path):
    """The issue's own case, through a real process: `difftex validate X -q`."""
    pipe = tmp_path / "p.yaml"
    pipe.write_text(PIPE.replace("test.", "nope."))
    proc = subprocess.run(
        [sys.executable, "-m", "difftex", "validate", str(pipe), "-q"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1 and proc.stderr.startswith("difftex: error: ")


# ------------------------------------------------------------------------- one prefix


def test_implicit_import_lines_have_one_prefix(work, tmp_path, capfd):
    """`difftex run ... --capture PHOTO_FOLDER`: the importer's summary already names difftex;
    the console line must not say it twice."""
    pipe, _ = work
    photos = photo_folder(tmp_path / "photos")
    assert main(["run", str(pipe), "--capture", str(photos), "--out", str(tmp_path / "o")]) == 0
    out, err = capfd.readouterr()
    lines = [line for line in (out + err).splitlines() if line.strip()]
    assert any(line.startswith("difftex: imported 3 frames") for line in lines), lines
    assert any(line.startswith("difftex: imported ") and " as " in line for line in lines), lines
    assert not any("difftex: difftex:" in line for line in lines), lines
    assert all(line.startswith("difftex: ") for line in lines), lines


def test_warnings_are_one_line_with_one_prefix(work, monkeypatch, capfd):
    import warnings

    def warn_twice(args):
        warnings.warn("difftex: our own warning", RuntimeWarning, stacklevel=2)
        warnings.warn("a library's warning", UserWarning, stacklevel=2)
        return 0

    monkeypatch.setattr(cli, "_cmd_plugins", warn_twice)
    assert main(["plugins"]) == 0
    err = capfd.readouterr().err.splitlines()
    assert err[0] == "difftex: our own warning"
    assert err[1].startswith("difftex: UserWarning: a library's warning (") and len(err) == 2
    assert main(["plugins", "-q"]) == 0
    assert capfd.readouterr() == ("", "")


# ------------------------------------------------------------------------- API wording


def test_api_errors_name_keywords_and_the_cli_names_flags(work, tmp_path, capfd):
    pipe, cap = work
    out = tmp_path / "o"
    difftex.run(pipe, capture=cap, out=out)
    with pytest.raises(OutputError) as caught:
        difftex.run(pipe, capture=cap, out=out)
    text = str(caught.value)
    assert "overwrite=True" in text and "out=..." in text and "--" not in text
    assert str(out) in text  # the file it is about is unchanged
    with pytest.raises(PipelineError) as caught:
        difftex.run(pipe, capture=cap, out=tmp_path / "o2", overrides=["seed"])
    assert str(caught.value).startswith("overrides=['seed']: override 'seed' is not KEY=VALUE")
    assert "write overrides=['STAGE_ID.PARAM=VALUE']" in str(caught.value)
    # the same errors through the CLI keep the flags
    capfd.readouterr()
    assert main(["run", str(pipe), "--capture", str(cap), "--out", str(out)]) == 2
    err = capfd.readouterr().err
    assert "pass --overwrite" in err and "overwrite=True" not in err
    assert (
        main(
            [
                "run",
                str(pipe),
                "--capture",
                str(cap),
                "--out",
                str(tmp_path / "o3"),
                "--set",
                "seed",
            ]
        )
        == 2
    )
    err = capfd.readouterr().err
    assert "--set seed: override" in err and "write --set STAGE_ID.PARAM=VALUE" in err
    # and the API is back to its own wording after a CLI call
    with pytest.raises(OutputError, match=r"overwrite=True"):
        difftex.run(pipe, capture=cap, out=out)


def test_api_wording_rewrites_only_known_flags():
    assert api_wording("pass --capture DIR") == "pass capture=DIR"
    assert api_wording("or pass --no-cache") == "or pass use_cache=False"
    assert api_wording("e.g. --set ncc.threshold=0.5") == "e.g. overrides=['ncc.threshold=0.5']"
    assert api_wording("choose an --out outside it") == "choose an out=... outside it"
    # a longer flag, a flag of another command and a quoted CLI command are left alone
    assert api_wording("--outside --overwrite-all --fps") == "--outside --overwrite-all --fps"
    quoted = "run 'difftex import SOURCE --out OUT' and pass --capture OUT"
    assert api_wording(quoted) == "run 'difftex import SOURCE --out OUT' and pass capture=OUT"
    for text in ("pass --overwrite to replace it, or choose another --out", quoted):
        assert api_wording(api_wording(text)) == api_wording(text)
