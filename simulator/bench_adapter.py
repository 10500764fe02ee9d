"""The simulator as a renderer for ``difftex bench`` (entry-point group ``difftex.renderers``).

The framework never imports the simulator; benchmark suites that name scene files find this
function through the entry point ``scene = "difftex.simulator.bench_adapter:capture_for_scene"``.
"""

from __future__ import annotations

from pathlib import Path


def capture_for_scene(scene_path: str, sets: dict, cache_dir: str | None = None) -> str:
    """The capture directory of ``scene_path`` with dotted ``sets`` applied, rendered once and
    cached by content digest (in ``cache_dir``, else the user cache). Bad scene files or values
    raise :class:`difftex.errors.YamlError` with file:line."""
    from .cache import cached_capture
    from .scene import builtin_scene_path, load_scene

    path = Path(scene_path)
    if path.suffix not in (".yaml", ".yml") and not path.exists():
        path = builtin_scene_path(scene_path)
    spec = load_scene(path, values=dict(sets or {}))
    return str(cached_capture(spec, cache_dir))
