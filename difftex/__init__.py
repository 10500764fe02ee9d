"""difftex: the specular-free diffuse texture of a flat material from many phone photos.

The framework (this package) knows the capture format, the stage plugin registry, pipelines, the
runner, metrics and the CLI; the stages themselves are plugins (``difftex.plugins`` and any
package that registers in the ``difftex.stages`` entry-point group).
"""

__version__ = "0.1.0"
__import__("os").environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # before any cv2 import
# OpenCV's own OpenCL (T-API, which difftex never uses) would load the system's OpenCL drivers at
# its first call, before difftex.opencl points PoCL's kernel cache into difftex's cache folder:
# a system PoCL would then read its cache folder from HOME for the whole process
__import__("os").environ.setdefault("OPENCV_OPENCL_RUNTIME", "disabled")

from .errors import DifftexError  # noqa: E402,F401


def run(pipeline, capture=None, out=None, overrides=(), **options):
    """Run ``pipeline`` (a YAML path) on ``capture`` into ``out``; returns the report dict.

    Mirrors ``difftex run``: ``overrides`` are ``"stage.param=value"`` strings; ``options`` are
    the runner's keyword options (``use_cache``, ``overwrite``, ``debug``, ``cache_dir``).
    """
    from .api import run as _run

    return _run(pipeline, capture=capture, out=out, overrides=overrides, **options)
