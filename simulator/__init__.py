"""The simulated capture rig (import name difftex.simulator); the only code that imports Mitsuba.

``simulate(scene, out_dir)`` renders a scene (see :mod:`.scene` and docs/simulator.md) into a
capture directory with ground truth; :func:`load_scene` reads a scene file. Mitsuba is imported
lazily, on the first render.
"""

SIMULATOR_VERSION = "1"

from difftex.thirdparty import redirect_drjit  # noqa: E402

redirect_drjit()  # Dr.Jit's kernel cache under difftex's, not ~/.drjit: before any Mitsuba import

from .scene import Scene, load_scene  # noqa: E402,F401


def simulate(scene, out_dir, progress=None):
    """Render ``scene`` (a :class:`Scene` or a scene file path) into ``out_dir``."""
    from .rig import simulate as _simulate

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    return _simulate(scene, out_dir, progress)
