"""``difftex cache info|clean``: sizes per kind, and a clean that removes only cache entries.

Never anything outside the cache root, never through a symbolic link, never a root that holds
anything but difftex's kind folders, never an entry a running process holds or is building.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import save_photo, textured_images

from difftex.cli import main

DAY = 86400


def put(path: Path, size: int, age_days: float = 0.0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    if age_days:
        set_age(path, age_days)
    return path


def set_age(path: Path, age_days: float) -> None:
    when = time.time() - age_days * DAY
    os.utime(path, (when, when), follow_symlinks=False)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A cache of every kind: 2 stage entries, 1 import (+ its record), 1 capture, 2 PoCL
    files, 2 third-party files; a folder outside it that a link inside points to."""
    root = tmp_path / "cache"
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(root))
    put(root / "stages/ab/ab01/entry.json", 1000)
    put(root / "stages/cd/cd02/0.npz", 3000)
    put(root / "imports/k1/frames/0000.png", 2000)
    put(root / "imports/k1.json", 100)
    put(root / "captures/studio-1/capture.yaml", 500)
    put(root / "pocl/kcache/x.so", 700)
    put(root / "pocl/other.bin", 300)
    put(root / "thirdparty/drjit/k.llvm.v6.bin", 400)
    put(root / "thirdparty/pytools/pdict.sqlite", 600)
    outside = tmp_path / "precious"
    put(outside / "keep.txt", 10)
    (root / "stages/ab/ab99").symlink_to(outside, target_is_directory=True)
    return root, outside


def cli(capsys, *argv):
    capsys.readouterr()
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def entries(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*"))


def test_info_gives_size_and_entries_per_kind(cache, capsys):
    root, _ = cache
    rc, out, _ = cli(capsys, "cache", "info")
    assert rc == 0
    lines = {line.split()[0]: line for line in out.splitlines()[1:] if line.startswith("  ")}
    assert str(root) in out.splitlines()[0]
    assert "4.0 KB" in lines["stages"] and " 3 entries" in lines["stages"]  # the link counts
    assert "2.1 KB" in lines["imports"] and " 1 entries" in lines["imports"]  # 2000 + 100 B
    assert "500 B" in lines["captures"] and "1000 B" in lines["pocl"]
    assert "1000 B" in lines["thirdparty"] and " 2 entries" in lines["thirdparty"]


def test_clean_removes_entries_keeps_kind_folders_and_never_follows_links(cache, capsys):
    root, outside = cache
    rc, out, _ = cli(capsys, "cache", "clean")
    assert rc == 0 and "removed 9 entries" in out
    assert entries(root) == [
        "captures",
        "imports",
        "pocl",
        "stages",
        "stages/ab",
        "stages/cd",
        "thirdparty",
        "thirdparty/drjit",
        "thirdparty/pytools",
    ]
    assert (outside / "keep.txt").read_bytes() == b"x" * 10  # the link went, not its target


def test_dry_run_lists_and_removes_nothing(cache, capsys):
    root, _ = cache
    before = entries(root)
    rc, out, _ = cli(capsys, "cache", "clean", "--dry-run")
    assert rc == 0 and entries(root) == before
    assert "would remove 9 entries" in out and f"would remove {root / 'imports/k1'}" in out


def test_kind_and_older_than_select_entries(cache, capsys):
    root, _ = cache
    set_age(root / "stages/ab/ab01", 10)
    rc, _, _ = cli(capsys, "cache", "clean", "--kind", "stages", "--older-than", "5")
    assert rc == 0
    assert not (root / "stages/ab/ab01").exists()
    assert (root / "stages/cd/cd02/0.npz").exists() and (root / "pocl/other.bin").exists()
    rc, _, _ = cli(capsys, "-q", "cache", "clean", "--kind", "imports", "--kind", "pocl")
    assert rc == 0
    assert not (root / "imports/k1").exists() and not (root / "imports/k1.json").exists()
    assert list((root / "pocl").iterdir()) == [] and (root / "stages/cd/cd02").exists()


def test_quiet_prints_nothing(cache, capsys):
    rc, out, err = cli(capsys, "-q", "cache", "clean")
    assert rc == 0 and out == "" and err == ""


def test_an_entry_being_built_is_kept_until_stale(cache, capsys):
    root, _ = cache
    fresh = put(root / "stages/ab/.ab03.tmp1/entry.json", 10).parent
    stale = put(root / "stages/ab/.ab04.tmp2/entry.json", 10).parent
    set_age(stale, 2)
    assert cli(capsys, "cache", "clean")[0] == 0
    assert fresh.exists() and not stale.exists()


@pytest.mark.parametrize("foreign", ["notes.txt", ".bashrc", "Documents"])
def test_a_root_that_is_not_a_difftex_cache_is_refused(cache, capsys, foreign):
    root, _ = cache
    put(root / foreign, 5) if "." in foreign else (root / foreign).mkdir()
    before = entries(root)
    rc, out, err = cli(capsys, "cache", "clean")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("difftex: error: ")
    assert "does not look like a difftex cache" in lines[0] and foreign in lines[0]
    assert entries(root) == before


def test_bad_older_than_is_refused(cache, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["cache", "clean", "--older-than", "-1"])
    assert exc.value.code == 2


def test_an_import_in_use_by_a_run_is_kept(tmp_path, monkeypatch, capsys):
    """A process that resolved ``--capture PHOTOS`` holds the cached import; clean skips it
    while the process lives and removes it after."""
    root = tmp_path / "cache"
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(root))
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, img in enumerate(textured_images(3)):
        save_photo(folder / f"IMG_{i}.png", img)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from difftex.api import resolve_capture; "
            "cap = resolve_capture(sys.argv[1]); print(cap.root, flush=True); sys.stdin.read()",
            str(folder),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "DIFFTEX_CACHE_DIR": str(root)},
    )
    try:
        held = Path(holder.stdout.readline().strip())
        assert held.parent == root / "imports" and (held / "capture.yaml").is_file()
        rc, out, _ = cli(capsys, "cache", "clean", "--kind", "imports")
        assert rc == 0 and "1 in use" in out
        assert (held / "capture.yaml").is_file()
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    rc, out, _ = cli(capsys, "cache", "clean", "--kind", "imports")
    assert rc == 0 and not held.exists() and list((root / "imports").iterdir()) == []
