"""The stage cache and the implicit import never trust a stale or tampered entry, and the files
they read (and :mod:`difftex.safeio` in general) can never hang, exhaust memory or crash a run."""

from __future__ import annotations

import os
import threading

import pytest
from helpers import DOUBLE

from difftex.errors import DifftexError
from difftex.safeio import UnsafeFileError, open_regular, read_regular

# ---------------------------------------------------------------- safeio


def _in_thread(fn, timeout=20.0):
    """Run ``fn`` in a daemon thread and return (finished, result-or-exception), so a test of
    a FIFO fails instead of hanging the suite when the helper blocks."""
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            box["value"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    return not t.is_alive(), box.get("value")


def test_read_regular_normal_file(tmp_path):
    p = tmp_path / "a.bin"
    p.write_bytes(b"x" * 100)
    assert read_regular(p, 100) == b"x" * 100
    with open_regular(p, 100) as f:
        assert f.read(3) == b"xxx"


def test_read_regular_refuses_a_fifo_without_blocking(tmp_path):
    fifo = tmp_path / "entry.json"
    os.mkfifo(fifo)
    finished, value = _in_thread(lambda: read_regular(fifo, 1 << 20, what="cache entry"))
    assert finished, "read_regular blocked on a FIFO"
    assert isinstance(value, UnsafeFileError) and isinstance(value, DifftexError)
    assert "FIFO" in value.reason and str(fifo) in str(value)
    assert "\n" not in str(value)


def test_read_regular_refuses_dev_zero_and_a_symlink_to_it(tmp_path):
    link = tmp_path / "out.npz"
    link.symlink_to("/dev/zero")
    for path in ("/dev/zero", link):
        with pytest.raises(UnsafeFileError, match="character device"):
            read_regular(path, 1 << 20)
    # with follow_symlinks=False the link itself is refused
    with pytest.raises(UnsafeFileError, match="symbolic link"):
        read_regular(link, 1 << 20, follow_symlinks=False)


def test_read_regular_refuses_a_directory(tmp_path):
    with pytest.raises(UnsafeFileError, match="directory"):
        read_regular(tmp_path, 1 << 20)


def test_read_regular_refuses_an_oversized_sparse_file_before_reading(tmp_path):
    p = tmp_path / "big.npz"
    with open(p, "wb") as f:
        f.truncate(1 << 40)  # 1 TiB, sparse: costs no disk
    with pytest.raises(UnsafeFileError, match="too large") as info:
        read_regular(p, 1 << 20)
    assert str(1 << 40) in info.value.reason
    # the limit is inclusive
    q = tmp_path / "edge.bin"
    q.write_bytes(b"y" * 10)
    assert len(read_regular(q, 10)) == 10
    with pytest.raises(UnsafeFileError, match="too large"):
        read_regular(q, 9)


def test_read_regular_missing_file(tmp_path):
    with pytest.raises(UnsafeFileError, match="does not exist"):
        read_regular(tmp_path / "nope", 10)
    with pytest.raises(UnsafeFileError):
        read_regular(tmp_path / "nope" / "under-a-missing", 10)


# ---------------------------------------------------------------- the stage cache

import errno  # noqa: E402
import hashlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from difftex import cache as cache_mod  # noqa: E402
from difftex.artifacts import Image, Quad  # noqa: E402
from difftex.cache import StageCache  # noqa: E402

KEY = hashlib.sha256(b"a stage").hexdigest()
REPO = Path(__file__).resolve().parent.parent


def _quad():
    corners = np.array([[1.0, 2.0], [30.0, 2.5], [29.0, 20.0], [0.5, 19.0]])
    return Quad(corners=corners, aspect=1.33, info={"score": 0.5})


def _stored(tmp_path, artifacts=None):
    cache = StageCache(tmp_path / "cache")
    artifacts = artifacts or {"quad": _quad()}
    cache.store(KEY, artifacts, {"record": {"n": 1}})
    entry = cache._dir(KEY)
    assert (entry / "entry.json").is_file()
    return cache, entry


def _load(cache, caplog, outputs=None):
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="difftex"):
        return cache.load(KEY, outputs or {"quad": Quad})


def test_a_stored_entry_loads_back_exactly(tmp_path, caplog):
    cache, _ = _stored(tmp_path)
    got, record = _load(cache, caplog)
    assert got["quad"].aspect == 1.33 and np.array_equal(got["quad"].corners, _quad().corners)
    assert record == {"record": {"n": 1}} and not caplog.records


@pytest.mark.parametrize("edit", ["aspect", "record", "drop-digest", "key", "format"])
def test_edited_metadata_is_a_miss_with_a_warning(tmp_path, caplog, edit):
    """The issue's case: aspect * 1.5 in entry.json was trusted; any edit is now a miss."""
    cache, entry = _stored(tmp_path)
    meta = json.loads((entry / "entry.json").read_text())
    if edit == "aspect":
        meta["outputs"]["quad"]["meta"]["aspect"] *= 1.5
    elif edit == "record":
        meta["record"]["record"]["n"] = 2
    elif edit == "drop-digest":
        del meta["digest"]
    elif edit == "key":
        meta["key"] = "0" * 64
    else:
        meta["format"] = 1
    (entry / "entry.json").write_text(json.dumps(meta))
    assert _load(cache, caplog) is None
    assert any("damaged" in r.getMessage() for r in caplog.records)
    assert not entry.exists()  # discarded, so the recomputed entry can be stored
    cache.store(KEY, {"quad": _quad()}, {"record": {"n": 1}})
    assert _load(cache, caplog)[0]["quad"].aspect == 1.33


def _image():
    pixels = np.random.default_rng(1).random((12, 16, 3), dtype=np.float32)
    return Image(pixels=pixels, valid=pixels[..., 0] > 0.5)


def test_an_edited_payload_is_a_miss(tmp_path, caplog):
    cache, entry = _stored(tmp_path, {"diffuse": _image()})
    meta = json.loads((entry / "entry.json").read_text())
    npz = entry / meta["outputs"]["diffuse"]["arrays"]
    raw = bytearray(npz.read_bytes())
    raw[-200] ^= 1
    npz.write_bytes(bytes(raw))
    assert _load(cache, caplog, {"diffuse": Image}) is None
    assert any("checksum" in r.getMessage() for r in caplog.records)


def test_a_fifo_in_place_of_an_entry_file_does_not_hang(tmp_path, caplog):
    for victim in ("entry.json", "0.npz"):
        cache, entry = _stored(tmp_path / victim, {"diffuse": _image()})
        (entry / victim).unlink()
        os.mkfifo(entry / victim)
        finished, value = _in_thread(lambda cache=cache: _load(cache, caplog, {"diffuse": Image}))
        assert finished, f"a FIFO as {victim} hung the load"
        assert value is None
        assert any("FIFO" in r.getMessage() for r in caplog.records)


def test_a_payload_linked_to_dev_zero_is_refused_without_reading(tmp_path):
    """In a fresh process, so that its peak memory is this load's alone."""
    cache, entry = _stored(tmp_path, {"diffuse": _image()})
    (entry / "0.npz").unlink()
    (entry / "0.npz").symlink_to("/dev/zero")
    script = (
        "import resource, sys, logging\n"
        "from difftex.cache import StageCache\nfrom difftex.artifacts import Image\n"
        f"got = StageCache(sys.argv[1]).load({KEY!r}, {{'diffuse': Image}})\n"
        "peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n"
        "print(got is None, peak)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "cache")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    missed, peak = done.stdout.split()
    assert missed == "True" and int(peak) < 2**30
    assert "symbolic link" in done.stderr


def test_a_payload_that_expands_beyond_its_size_is_refused(tmp_path, caplog):
    """A deflated member would make np.load allocate far more than the file's size."""
    import zipfile

    cache, entry = _stored(tmp_path, {"diffuse": _image()})
    buf = io.BytesIO()
    big = np.zeros((4096, 1024), dtype=np.float32)
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("pixels.npy", "w") as member:
            np.lib.format.write_array(member, big)
    raw = buf.getvalue()
    (entry / "0.npz").write_bytes(raw)
    meta = json.loads((entry / "entry.json").read_text())
    meta["outputs"]["diffuse"].update(sha256=hashlib.sha256(raw).hexdigest(), size=len(raw))
    meta["digest"] = cache_mod._body_digest(meta)  # a consistent forgery
    (entry / "entry.json").write_bytes(cache_mod._canonical(meta))
    assert _load(cache, caplog, {"diffuse": Image}) is None
    assert any("expands" in r.getMessage() for r in caplog.records)


def test_disk_full_while_storing_warns_once_and_never_fails(tmp_path, caplog, monkeypatch):
    calls = []

    def full(path, raw):
        calls.append(path)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cache_mod, "_write_file", full)
    cache = StageCache(tmp_path / "cache")
    with caplog.at_level(logging.WARNING, logger="difftex"):
        cache.store(KEY, {"diffuse": _image()}, {})
        cache.store(hashlib.sha256(b"other").hexdigest(), {"diffuse": _image()}, {})
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "No space left" in warnings[0]
    assert "DIFFTEX_CACHE_DIR" in warnings[0]
    assert len(calls) == 1  # the second store was skipped
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.is_file() or p.name.startswith(".")]
    assert cache.load(KEY, {"diffuse": Image}) is None


def test_a_cache_root_under_a_regular_file_is_no_cache(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cache = StageCache(blocker / "cache")
    with caplog.at_level(logging.WARNING, logger="difftex"):
        assert cache.load(KEY, {"quad": Quad}) is None
        cache.store(KEY, {"quad": _quad()}, {})
    assert [r for r in caplog.records if "cannot write the stage cache" in r.getMessage()]
    assert blocker.read_text() == "not a folder"


# ---------------------------------------------------------------- whole runs


def _cli(argv, env):
    """``python -m difftex`` in a subprocess (its own environment); (rc, stderr)."""
    done = subprocess.run(
        [sys.executable, "-m", "difftex", *argv],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, **env},
    )
    return done.returncode, done.stderr


NUMPY = str(REPO / "pipelines" / "numpy.yaml")


@pytest.mark.slow
def test_a_tampered_quad_entry_is_recomputed_in_a_run(sim_capture, tmp_path):
    """The issue's reproduction: aspect * 1.5 in the fit stage's entry changed texture_size."""
    env = {"DIFFTEX_CACHE_DIR": str(tmp_path / "cache")}
    base = ["run", NUMPY, "--capture", str(sim_capture), "--no-debug"]
    rc, err = _cli([*base, "--out", str(tmp_path / "a")], env)
    assert rc == 0, err
    first = json.loads((tmp_path / "a" / "report.json").read_text())
    tampered = 0
    for path in (tmp_path / "cache" / "stages").glob("*/*/entry.json"):
        meta = json.loads(path.read_text())
        for info in meta["outputs"].values():
            if info["kind"] == "quad":
                info["meta"]["aspect"] *= 1.5
                tampered += 1
                path.write_text(json.dumps(meta))
    assert tampered == 1
    rc, err = _cli([*base, "--out", str(tmp_path / "b")], env)
    assert rc == 0, err
    assert "damaged" in err
    second = json.loads((tmp_path / "b" / "report.json").read_text())
    assert second["texture_size"] == first["texture_size"]
    cached = {s["id"]: s["cached"] for s in second["stages"]}
    assert cached["fit"] is False and cached["select"] is True
    assert (tmp_path / "b" / "texture.png").read_bytes() == (
        tmp_path / "a" / "texture.png"
    ).read_bytes()


@pytest.mark.slow
def test_a_run_with_an_unusable_cache_dir_goes_on_without_it(sim_capture, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, err = _cli(
        ["run", NUMPY, "--capture", str(sim_capture), "--no-debug", "--out", str(tmp_path / "out")],
        {"DIFFTEX_CACHE_DIR": str(blocker / "c")},
    )
    assert rc == 0, err
    assert "cannot write the stage cache" in err and (tmp_path / "out" / "texture.png").is_file()


# ---------------------------------------------------------------- the implicit import

from difftex.capture import open_capture  # noqa: E402
from difftex.importer import import_folder  # noqa: E402


def _bmp_folder(folder: Path, seed: int, n: int = 3) -> list[np.ndarray]:
    """``n`` random BMP photos (a BMP's size depends only on its dimensions)."""
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(n)]
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"{i}.bmp"), image)
    return images


def test_photos_rewritten_with_the_same_size_and_mtime_are_imported_again(tmp_path, monkeypatch):
    """The issue's stale import: same names, sizes and mtimes, new pixels."""
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "photos"
    _bmp_folder(folder, seed=0)
    first = import_folder(folder)
    stamps = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.iterdir()}
    new = _bmp_folder(folder, seed=1)
    for p in folder.iterdir():
        size, mtime = stamps[p.name]
        assert p.stat().st_size == size
        os.utime(p, ns=(mtime, mtime))
    second = import_folder(folder)
    assert second != first
    cap = open_capture(second)
    assert all(np.array_equal(cap.load_raw(i), new[i]) for i in range(3))
    assert import_folder(folder) == second  # unchanged now: reused


@pytest.mark.parametrize("edit", ["capture.yaml", "frame", "record", "extra file"])
def test_an_edited_import_is_imported_again(tmp_path, monkeypatch, caplog, edit):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "photos"
    images = _bmp_folder(folder, seed=0)
    target = import_folder(folder)
    yaml_before = (target / "capture.yaml").read_bytes()
    if edit == "capture.yaml":
        (target / "capture.yaml").write_text(
            yaml_before.decode().replace("reference: 0", "reference: 2")
        )
    elif edit == "frame":
        frame = next(p for p in target.rglob("*.png"))
        frame.unlink()  # a new file, not the photo's inode
        cv2.imwrite(str(frame), np.zeros((24, 32, 3), np.uint8))
    elif edit == "record":
        record = target.with_suffix(".json")
        record.write_text(record.read_text().replace('"format": 1', '"format": 9'))
    else:
        (target / "frames" / "extra.png").write_bytes(b"x")
    with caplog.at_level(logging.WARNING, logger="difftex.importer"):
        again = import_folder(folder)
    assert again == target
    assert any("stale or damaged" in r.getMessage() for r in caplog.records)
    assert (target / "capture.yaml").read_bytes() == yaml_before
    cap = open_capture(again)
    assert all(np.array_equal(cap.load_raw(i), images[i]) for i in range(3))
    assert not (target / "frames" / "extra.png").exists()


def test_a_fifo_among_the_photos_does_not_hang_the_import_digest(tmp_path, monkeypatch):
    from difftex.importer.implicit import file_digest

    os.mkfifo(tmp_path / "x.jpg")
    finished, value = _in_thread(lambda: file_digest(tmp_path / "x.jpg"))
    assert finished and isinstance(value, UnsafeFileError)


def test_a_photo_folder_with_an_unusable_cache_dir_is_exit_2(tmp_path):
    folder = tmp_path / "photos"
    _bmp_folder(folder, seed=0)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, err = _cli(
        ["run", NUMPY, "--capture", str(folder), "--out", str(tmp_path / "out")],
        {"DIFFTEX_CACHE_DIR": str(blocker / "cache")},
    )
    assert rc == 2, err
    line = err.strip().splitlines()[-1]
    assert str(blocker / "cache" / "imports") in line and "DIFFTEX_CACHE_DIR" in line
    assert blocker.read_text() == "x" and not (tmp_path / "out").exists()


# ---------------------------------------------------------------- PoCL's kernel cache

from difftex import opencl  # noqa: E402


@pytest.fixture
def pocl_env(monkeypatch, tmp_path):
    # configure_pocl_cache writes these into os.environ: set then delete through monkeypatch so
    # teardown restores them (a bare delenv of an absent variable records nothing to undo)
    for name in ("POCL_CACHE_DIR", "POCL_KERNEL_CACHE"):
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path


def test_pocl_cache_on_a_full_file_system_is_switched_off(pocl_env, monkeypatch):
    real = os.statvfs

    def full(path):
        st = real(path)
        return os.statvfs_result(
            (
                st.f_bsize,
                st.f_frsize,
                st.f_blocks,
                0,
                0,
                st.f_files,
                st.f_ffree,
                st.f_favail,
                st.f_flag,
                st.f_namemax,
            )
        )

    monkeypatch.setattr(os, "statvfs", full)
    assert opencl.configure_pocl_cache() is None
    assert os.environ["POCL_KERNEL_CACHE"] == "0" and "POCL_CACHE_DIR" not in os.environ


def test_pocl_cache_under_a_regular_file_is_switched_off(pocl_env, monkeypatch):
    (pocl_env / "file").write_text("x")
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(pocl_env / "file" / "cache"))
    assert opencl.configure_pocl_cache() is None
    assert os.environ["POCL_KERNEL_CACHE"] == "0"
    monkeypatch.setenv("POCL_CACHE_DIR", str(pocl_env / "file" / "pocl"))  # explicit, unusable
    monkeypatch.delenv("POCL_KERNEL_CACHE")
    assert opencl.configure_pocl_cache() is None and os.environ["POCL_KERNEL_CACHE"] == "0"


def test_pocl_cache_in_a_writable_folder_is_used(pocl_env):
    assert opencl.configure_pocl_cache() == str(pocl_env / "cache" / "pocl")
    assert "POCL_KERNEL_CACHE" not in os.environ


@pytest.mark.opencl
def test_a_fresh_process_with_an_unusable_cache_builds_kernels(tmp_path):
    """With the cache dir under a file, a kernel still builds and runs (no SIGABRT)."""
    pytest.importorskip("pyopencl")
    if opencl.get_context() is None:
        pytest.skip(opencl.no_device_reason())
    script = (
        "import os, pyopencl as cl\nfrom difftex import opencl\n"
        "ocl = opencl.get_context()\nassert ocl is not None, opencl.no_device_reason()\n"
        "buf = cl.Buffer(ocl.context, cl.mem_flags.READ_WRITE, 256)\n"
        f"k = opencl.get_kernel(opencl.build_program(ocl, {DOUBLE!r}), 'twice')\n"
        "k(ocl.queue, (64,), None, buf)\nocl.queue.finish()\n"
        "print(os.environ.get('POCL_KERNEL_CACHE'))\n"
    )
    (tmp_path / "file").write_text("x")
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("POCL_CACHE_DIR", "POCL_KERNEL_CACHE", opencl.ENV_DEVICE)
    }
    env["DIFFTEX_CACHE_DIR"] = str(tmp_path / "file" / "cache")
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["0"]
