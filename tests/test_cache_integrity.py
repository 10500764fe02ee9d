"""The stage cache and the implicit import never trust a stale or tampered entry, and the files
they read (and :mod:`difftex.safeio` in general) can never hang, exhaust memory or crash a run."""
from __future__ import annotations

import os
import threading

import pytest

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
