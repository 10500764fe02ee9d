"""Files difftex writes get the umask's modes, and nothing is written outside its cache.

Run outputs (texture.png, diffuse.png, report.json, debug/*), ``simulate``'s capture and
``import``'s capture are written through temporary files (``mkstemp`` makes them 0600) and
renamed into place; they must end up 0666 less the umask, like any tool's output. Each command
runs in a subprocess whose umask is set first (the umask is per process). Third-party caches
(Dr.Jit, pytools, pyopencl, matplotlib) go under ``$DIFFTEX_CACHE_DIR`` (difftex.thirdparty).
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import save_photo, textured_images, write_video

pytestmark = pytest.mark.slow  # whole pipelines or suites: not in the quick run (-m "not slow")
REPO = Path(__file__).resolve().parent.parent
SIM = [
    "--set",
    "camera.width=160",
    "--set",
    "camera.height=120",
    "--set",
    "trajectory.frames=8",
    "--set",
    "render.spp=4",
]
#: the subprocess: set the umask, then run difftex's command line
SCRIPT = (
    "import os, sys; os.umask(int(sys.argv[1], 8)); from difftex.cli import main; "
    "sys.exit(main(sys.argv[2:]))"
)
#: environment variables that would move a library's cache and hide a write to HOME
REDIRECTS = (
    "XDG_CACHE_HOME",
    "DRJIT_CACHE_DIR",
    "MPLCONFIGDIR",
    "POCL_CACHE_DIR",
    "POCL_KERNEL_CACHE",
    "XDG_CONFIG_HOME",
)


def environment(home: Path, cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in REDIRECTS}
    env.update(HOME=str(home), DIFFTEX_CACHE_DIR=str(cache))
    return env


def difftex(umask: str, env: dict, cwd: Path, *argv: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, umask, *argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


def modes(root: Path) -> dict[str, int]:
    """``{relative path: permission bits}`` of everything under ``root`` (itself as '.')."""
    found = {".": stat.S_IMODE(root.stat().st_mode)}
    for path in root.rglob("*"):
        found[path.relative_to(root).as_posix()] = stat.S_IMODE(path.lstat().st_mode)
    return found


def assert_modes(root: Path, umask: int) -> None:
    found = modes(root)
    wrong = {
        rel: oct(mode)
        for rel, mode in found.items()
        if mode != (0o777 if (root / rel).is_dir() else 0o666) & ~umask
    }
    assert not wrong, f"under umask {umask:03o}: {wrong}"


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One cache for every umask, so the second simulate publishes a render the first one
    cached under umask 077 (its files 0600 in the cache)."""
    root = tmp_path_factory.mktemp("modes")
    (root / "home").mkdir()
    return root


@pytest.mark.parametrize("umask", ["077", "022"])  # 077 first: it fills the shared cache
def test_run_simulate_and_import_outputs_follow_the_umask(shared, umask):
    work = shared / f"u{umask}"
    work.mkdir()
    env = environment(shared / "home", shared / "cache")
    difftex(umask, env, work, "simulate", "studio", "--out", "cap", *SIM)
    difftex(
        umask,
        env,
        work,
        "run",
        str(REPO / "pipelines" / "fast.yaml"),
        "--capture",
        "cap",
        "--out",
        "out",
    )
    photos = work / "photos"
    photos.mkdir()
    for i, img in enumerate(textured_images(4)):
        save_photo(photos / f"IMG_{i}.jpg", img)
    os.chmod(photos / "IMG_0.jpg", 0o600)  # a copied photo gets the umask's mode, not its own
    difftex(umask, env, work, "import", "photos", "--out", "imported")
    write_video(work / "clip.avi", textured_images(12, seed=1))
    difftex(umask, env, work, "import", "clip.avi", "--out", "from_video", "--count", "4")

    mask = int(umask, 8)
    out = modes(work / "out")
    for name in ("texture.png", "diffuse.png", "report.json"):
        assert out[name] == 0o666 & ~mask, (name, oct(out[name]))
    assert any(rel.startswith("debug/") for rel in out)
    for folder in ("out", "cap", "imported", "from_video"):
        assert_modes(work / folder, mask)
    assert {"capture.yaml", "frames/0000.png", "ground_truth/truth.yaml"} <= set(
        modes(work / "cap")
    )
    assert (work / "imported" / "capture.yaml").is_file()
    assert len(list((work / "from_video" / "frames").iterdir())) >= 2


@pytest.mark.render
@pytest.mark.opencl
def test_nothing_is_written_under_home(tmp_path):
    """simulate (a fresh render: Dr.Jit compiles), an OpenCL run (pyopencl, pytools, PoCL) and
    a bench figure (matplotlib) with HOME an empty folder: HOME stays empty, and the libraries'
    caches are under difftex's."""
    home = tmp_path / "home"
    home.mkdir()
    cache = tmp_path / "cache"
    env = environment(home, cache)
    difftex("022", env, tmp_path, "simulate", "studio", "--out", "cap", *SIM)
    difftex(
        "022",
        env,
        tmp_path,
        "run",
        str(REPO / "pipelines" / "fast.yaml"),
        "--capture",
        "cap",
        "--out",
        "out",
    )
    plot = (
        "from pathlib import Path; from difftex.bench.plots import error_plot; "
        "error_plot({'runs': [{'scene': 's', 'pipeline': 'p', 'status': 'ok', "
        "'metrics': {'diffuse_mse': 1.0}}]}, Path('plot.png'))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", plot],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "plot.png").stat().st_size > 1000
    assert sorted(p.relative_to(home).as_posix() for p in home.rglob("*")) == []
    third = cache / "thirdparty"
    assert any((third / "drjit").iterdir()), "Dr.Jit's kernels are not in difftex's cache"
    assert list((third / "pytools").glob("pdict-*.sqlite")), "pytools' dict is elsewhere"
    assert (third / "matplotlib").is_dir()
    assert (cache / "pocl").is_dir()
