"""Rendered captures cached by content digest (scene digest + simulator code version).

A capture is built in a temporary folder beside its final place and renamed into place, so a
reader never sees half a capture and two processes simulating the same scene at once both end up
with one complete copy (the loser of the rename throws its copy away).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from difftex.cache import default_cache_dir

from .scene import Scene


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """``cache_dir``, else the framework's cache directory (``$DIFFTEX_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/difftex``, else ``~/.cache/difftex``)."""
    return Path(cache_dir) if cache_dir is not None else default_cache_dir()


def capture_key(scene: Scene) -> str:
    from .rig import code_version

    return f"{scene.name}-{scene.digest(code_version())[:20]}"


def build_atomically(final: Path, build: Callable[[Path], None]) -> Path:
    """Run ``build(tmp_dir)`` and rename the result to ``final`` unless it appeared meanwhile."""
    if (final / "capture.yaml").is_file():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        build(tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / "capture.yaml").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def cached_capture(scene: Scene, cache_dir: str | Path | None = None, progress=None) -> Path:
    """The capture directory of ``scene`` in the cache, simulated first if absent."""
    from .rig import simulate

    final = cache_root(cache_dir) / "captures" / capture_key(scene)
    return build_atomically(final, lambda tmp: simulate(scene, tmp, progress))
