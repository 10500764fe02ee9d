"""Shared fixtures (``ocl``: the OpenCL context for kernel tests).

Simulator fixtures (owned by the simulator): ``sim_capture`` is a small studio capture
(320x240, reference + 12 frames, ground truth) made once per test session;
``sim_capture_factory(scene_name, **overrides)`` makes (and caches per arguments for the session)
a small capture of any scene in scenes/, overrides as in
:func:`difftex.simulator.testing.make_capture` (``camera__width=480``, ``sets={...}``).
Both return the capture directory; open it with ``difftex.capture.open_capture``.

Markers (registered in pyproject.toml): ``render`` is added here to every test that uses a
render fixture (``sim_capture``, ``sim_capture_factory``, or one a module names in its
``RENDER_FIXTURES``), ``opencl`` to every test in a ``test_opencl*.py`` module or using ``ocl``
(or one a module names in its ``OPENCL_FIXTURES``); ``slow`` is set by the modules themselves.
``python -m pytest -m "not slow"`` is the quick run.
"""

from __future__ import annotations

import pytest

#: fixtures that render a capture with Mitsuba
RENDER_FIXTURES = {"sim_capture", "sim_capture_factory"}
#: fixtures that need an OpenCL device
OPENCL_FIXTURES = {"ocl"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        module = getattr(item, "module", None)
        if names & (RENDER_FIXTURES | set(getattr(module, "RENDER_FIXTURES", ()))):
            item.add_marker(pytest.mark.render)
        if item.path.name.startswith("test_opencl") or names & (
            OPENCL_FIXTURES | set(getattr(module, "OPENCL_FIXTURES", ()))
        ):
            item.add_marker(pytest.mark.opencl)


@pytest.fixture(scope="session")
def sim_capture_factory(tmp_path_factory):
    from difftex.simulator.testing import make_capture

    made = {}

    def make(scene_name: str = "studio", **overrides):
        key = (scene_name, repr(sorted(overrides.items(), key=lambda kv: kv[0])))
        if key not in made:
            out = tmp_path_factory.mktemp(f"sim-{scene_name}") / "capture"
            made[key] = make_capture(out, scene_name, **overrides)
        return made[key]

    return make


@pytest.fixture(scope="session")
def sim_capture(sim_capture_factory):
    return sim_capture_factory("studio")


@pytest.fixture(scope="session")
def ocl():
    """The OpenCL context the kernel tests run on; skips where no device exists."""
    from difftex import opencl

    context = opencl.get_context()
    if context is None:
        pytest.skip(opencl.no_device_reason())
    return context
