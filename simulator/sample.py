"""The built-in sample capture (entry point ``difftex.captures: sample``).

``difftex run`` without ``--capture`` uses it: simulated once from ``assets/sample.yaml`` into
the cache (about a minute on Mitsuba's scalar variant, seconds on llvm), reused afterwards.
Concurrent first uses are safe: each builds in its own temporary folder and renames it into place.
"""

from __future__ import annotations

import sys
from pathlib import Path

from difftex.console import note

from .cache import cache_root, cached_capture, capture_key
from .scene import ASSETS, load_scene

SAMPLE_SCENE = ASSETS / "sample.yaml"


def sample_capture(cache_dir: Path | None = None) -> Path:
    """Directory of the sample capture, simulating it on first use."""
    scene = load_scene(SAMPLE_SCENE)
    final = cache_root(cache_dir) / "captures" / capture_key(scene)
    if not (final / "capture.yaml").is_file():
        note(f"simulating the built-in sample capture into {final} (once)", file=sys.stderr)
    return cached_capture(scene, cache_dir)
