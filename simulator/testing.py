"""Small simulated captures for tests (other engineers' end-to-end tests use these).

``make_capture(out_dir, "studio", **overrides)`` renders a scene from ``scenes/`` at a small size
(320x240, 12 frames besides the reference, 4 spp: a few seconds) into ``out_dir`` and returns it.
Overrides are scene keys with ``__`` for the dots (``camera__width=480``,
``trajectory__frames=20``) or a ``sets={"camera.width": 480}`` mapping; they win over the small
defaults. tests/conftest.py wraps this in the ``sim_capture`` and ``sim_capture_factory`` fixtures.
"""

from __future__ import annotations

from pathlib import Path

from .scene import builtin_scene_path, load_scene

SMALL = {
    "camera.width": 320,
    "camera.height": 240,
    "trajectory.frames": 12,
    "render.spp": 4,
    "render.supersample": 2,
}


def small_values(sets: dict | None = None, **overrides) -> dict:
    values = dict(SMALL)
    values.update({k.replace("__", "."): v for k, v in overrides.items()})
    values.update(sets or {})
    return values


def make_capture(
    out_dir: str | Path,
    scene: str | Path = "studio",
    *,
    sets: dict | None = None,
    cache: bool = False,
    **overrides,
) -> Path:
    """Simulate a small capture of ``scene`` (a name in scenes/ or a path) into ``out_dir``.

    With ``cache=True`` the render goes through the user cache and ``out_dir`` is ignored (the
    cached directory is returned; do not modify it).
    """
    is_file = Path(scene).suffix in (".yaml", ".yml")
    path = Path(scene) if is_file else builtin_scene_path(str(scene))
    spec = load_scene(path, values=small_values(sets, **overrides))
    if cache:
        from .cache import cached_capture

        return cached_capture(spec)
    from .rig import simulate

    return simulate(spec, out_dir).directory
