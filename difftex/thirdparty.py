"""Third-party libraries' disk caches, kept under difftex's cache folder.

Left alone, the libraries difftex uses write outside it: Dr.Jit (the simulator's renderer)
keeps compiled kernels in ``~/.drjit``, pytools (under pyopencl) an SQLite file in
``~/.cache/pytools``, pyopencl binaries (GPU drivers only; PoCL caches for itself) in
``~/.cache/pyopencl``, and matplotlib (``difftex bench`` figures) its font list in
``~/.cache/matplotlib``. Each is pointed at ``<cache>/thirdparty/<name>`` (``<cache>`` is
:func:`difftex.cache.default_cache_dir`), so that ``difftex cache info`` sees it and
``difftex cache clean`` can remove it, by the environment variable the library reads, set
before the library is imported and never over a value the user set:

========== ===================== =============================================================
library    variable              when
========== ===================== =============================================================
Dr.Jit     ``DRJIT_CACHE_DIR``   on import of ``difftex.simulator``
pytools    ``XDG_CACHE_HOME``    only while :func:`import_pyopencl` imports pyopencl (pytools
                                 has no variable of its own; difftex's own cache folder also
                                 follows ``XDG_CACHE_HOME``, so it is restored at once)
pyopencl   (none)                ``cache_dir`` passed to ``Program.build``
matplotlib ``MPLCONFIGDIR``      before ``difftex bench`` imports matplotlib (also its config
                                 folder: a user's ``matplotlibrc`` is not read by bench figures,
                                 which keeps them alike on every machine)
========== ===================== =============================================================

A folder that cannot be made leaves the library's default in place (nothing fails).
PoCL's kernel cache is handled by :func:`difftex.opencl.configure_pocl_cache` (``<cache>/pocl``).
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

from .cache import default_cache_dir

THIRD_PARTY_DIR = "thirdparty"
_IMPORT_LOCK = threading.Lock()


def third_party_dir(name: str) -> Path:
    """``<cache>/thirdparty/<name>``, where library ``name`` keeps its files."""
    return default_cache_dir() / THIRD_PARTY_DIR / name


def _made(target: Path) -> bool:
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return True


def redirect(variable: str, name: str) -> str | None:
    """Set ``$variable`` to :func:`third_party_dir` ``(name)`` unless it is set already; returns
    the value in effect (None: unset, the library's default applies)."""
    current = os.environ.get(variable)
    if current:
        return current
    target = third_party_dir(name)
    if not _made(target):
        return None
    os.environ[variable] = str(target)
    return str(target)


def redirect_drjit() -> str | None:
    """Dr.Jit's kernel cache (read once, when Dr.Jit initialises)."""
    return redirect("DRJIT_CACHE_DIR", "drjit")


def redirect_matplotlib() -> str | None:
    """matplotlib's config and cache folder (read when matplotlib is imported)."""
    return redirect("MPLCONFIGDIR", "matplotlib")


def pyopencl_cache_dir() -> str | None:
    """The ``cache_dir`` for pyopencl's ``Program.build`` (its binary cache), or None."""
    target = third_party_dir("pyopencl")
    return str(target) if _made(target) else None


def import_pyopencl():
    """``import pyopencl`` with pytools' persistent dictionary (opened when
    ``pyopencl.invoker`` is imported) under difftex's cache; returns the module.

    pytools finds its folder through platformdirs, i.e. ``$XDG_CACHE_HOME/pytools``, so that
    variable is set for the import only, and only when the user has not set it."""
    with _IMPORT_LOCK:
        if "pyopencl.invoker" in sys.modules or os.environ.get("XDG_CACHE_HOME"):
            import pyopencl
            import pyopencl.invoker  # noqa: F401

            return pyopencl
        root = default_cache_dir() / THIRD_PARTY_DIR
        if not _made(root):
            import pyopencl

            return pyopencl
        os.environ["XDG_CACHE_HOME"] = str(root)
        try:
            import pyopencl
            import pyopencl.invoker  # noqa: F401
        finally:
            os.environ.pop("XDG_CACHE_HOME", None)
        return pyopencl
