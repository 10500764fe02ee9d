"""OpenCL for difftex stages: one device choice, programs built once, and a name for the report.

Every OpenCL stage goes through this module so that a run uses one device, compiles each kernel
once per process, and can say in ``report.json`` (``versions.opencl_device``) where its kernels
ran. The module holds no stage logic and imports no plugin: a plugin passes its kernel text in
(:func:`kernel_source` reads it from the plugin's own package).

Choosing the device (:func:`get_context`), first match wins:

1. the ``device`` argument (a stage's ``device`` parameter), else
2. the ``DIFFTEX_OPENCL_DEVICE`` environment variable, else
3. the first GPU, then the first accelerator, then the first device of any kind.

Of the devices a spec names, the first that opens and compiles a probe kernel is taken: a driver
that lists a device it cannot compile for (PoCL 3.0, as ``pip install pyopencl[pocl]`` brings it,
on a CPU newer than its LLVM 14: "unknown target CPU 'generic'") counts as no device.

A device spec is ``"P:D"`` (platform and device index, as :func:`list_devices` numbers them),
``"P"`` (a platform's preferred device), ``"gpu"``/``"cpu"``/``"accelerator"``, a case-insensitive
substring of the platform's name, vendor or version or of the device's name (``"pocl"``,
``"nvidia"``, ``"rtx"``), or ``"none"``/``"off"`` to switch OpenCL off, which makes every OpenCL
stage take its reference path.

API for kernel stages: :func:`context_for_stage` (device, fallback and report in one call),
:func:`get_context`, :func:`no_device_reason`, :func:`kernel_source`, :func:`build_program` and
:func:`get_kernel` (both cached), :func:`input_buffer` / :func:`output_buffer` / :func:`fetch`
(zero-copy on CPU devices), :func:`device_description` / :func:`used_device` for the report.

Without a usable device, :func:`context_for_stage` gives ``None`` after one ``ctx.warn`` (the stage
then runs its numpy/OpenCV reference), or raises :class:`~difftex.errors.StageError` (exit 2) when
the stage's ``strict`` parameter is true. :data:`OPENCL_PARAMS` are those two parameters, shared
by every OpenCL stage.

PoCL (the CPU OpenCL that ``pip install pyopencl[pocl]`` brings, no system package needed) keeps
compiled kernels on disk, which takes the LLVM compile (about a second per kernel) off every run
after the first. It reads ``POCL_CACHE_DIR`` once, when the OpenCL platforms are first listed in
the process; if that variable is unset when this module first lists them, it is pointed at
``pocl/`` in difftex's cache dir (:func:`difftex.cache.default_cache_dir`: ``$DIFFTEX_CACHE_DIR``,
else ``~/.cache/difftex``) so that difftex's caches live in one place. ``POCL_KERNEL_CACHE=0``
switches PoCL's cache off; an explicit ``POCL_CACHE_DIR`` is respected. Either folder must be
writable with some free space, else the cache is switched off with a warning (PoCL aborts the
process when a cache write fails). If other code
listed the platforms earlier in the same process, PoCL has already chosen its directory and the
setting has no effect (nothing breaks). PoCL also compiles a kernel again for each new work-group
size at its first launch; that is cached the same way.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import logging
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .cache import default_cache_dir
from .errors import StageError
from .params import Param
from .thirdparty import import_pyopencl, pyopencl_cache_dir

log = logging.getLogger("difftex")
ENV_DEVICE = "DIFFTEX_OPENCL_DEVICE"
DISABLED_SPECS = ("none", "off", "disabled")
#: every kernel is OpenCL C 1.2 without vendor extensions
BASE_OPTIONS = ("-cl-std=CL1.2",)

DEVICE_PARAM = Param(
    "device",
    "str",
    None,
    "OpenCL device: 'platform:device' indices, gpu/cpu, a name substring or 'none'; "
    "null = $DIFFTEX_OPENCL_DEVICE, else the first GPU, else the first device",
    nullable=True,
)
STRICT_PARAM = Param(
    "strict",
    "bool",
    False,
    "fail (exit 2) when no OpenCL device is available instead of falling back to the "
    "reference implementation",
)
OPENCL_PARAMS = (DEVICE_PARAM, STRICT_PARAM)


@dataclass(frozen=True)
class OpenCLContext:
    """A device with its context and in-order queue; ``description`` names it for reports."""

    context: Any  # pyopencl.Context
    queue: Any  # pyopencl.CommandQueue
    device: Any  # pyopencl.Device
    description: str
    index: tuple[int, int]

    @property
    def is_cpu(self) -> bool:
        import pyopencl as cl

        return bool(self.device.type & cl.device_type.CPU)


class _State:
    """Per-process caches (one object so :func:`reset` can drop them in tests)."""

    def __init__(self):
        self.platforms: list | None = None  # [(platform, [device, ...]), ...]
        self.platform_error: str | None = None
        self.contexts: dict[tuple[int, int], OpenCLContext] = {}
        self.context_errors: dict[tuple[int, int], str] = {}
        self.programs: dict[tuple, Any] = {}
        self.kernels: dict[tuple[int, str], Any] = {}
        self.build_seconds: dict[tuple, float] = {}
        self.used: list[str] = []


_state = _State()


def reset() -> None:
    """Forget platforms, contexts and built programs (tests that hide the platforms use this)."""
    global _state
    _state = _State()


def configure_pocl_cache() -> str | None:
    """Point PoCL's kernel cache into difftex's cache dir unless ``POCL_CACHE_DIR`` is set, and
    switch it off (``POCL_KERNEL_CACHE=0``) when that folder is not writable or its file system
    has less than :data:`POCL_MIN_FREE_BYTES` free: PoCL aborts the whole process (SIGABRT) when
    a kernel cache write fails, where difftex would only lose the cache.

    Only effective before the platforms are first listed in the process; returns the directory
    PoCL will use, or None when its cache is off.
    """
    if os.environ.get("POCL_KERNEL_CACHE", "").strip() == "0":
        return None
    current = os.environ.get("POCL_CACHE_DIR")
    target = Path(current) if current else default_cache_dir() / "pocl"
    reason = _unusable_cache_dir(target)
    if reason is not None:
        os.environ["POCL_KERNEL_CACHE"] = "0"
        log.warning(
            "PoCL's kernel cache at %s is off (%s); kernels are compiled on every run",
            target,
            reason,
        )
        return None
    os.environ["POCL_CACHE_DIR"] = str(target)
    return str(target)


#: the free space PoCL's kernel cache folder needs before difftex lets PoCL write there
POCL_MIN_FREE_BYTES = 64 * 2**20


def _unusable_cache_dir(target: Path) -> str | None:
    """Why PoCL could not write its cache in ``target`` (made if absent), or None."""
    try:
        target.mkdir(parents=True, exist_ok=True)
        fs = os.statvfs(target)
        if fs.f_bavail * fs.f_frsize < POCL_MIN_FREE_BYTES:
            return f"less than {POCL_MIN_FREE_BYTES // 2**20} MB free"
        with tempfile.TemporaryFile(dir=target) as probe:  # permissions, read-only, quota
            probe.write(b"\0" * 4096)
            probe.flush()
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def _load_platforms() -> list:
    if _state.platforms is not None or _state.platform_error is not None:
        return _state.platforms or []
    # before pyopencl loads: a PoCL it brings in (Debian's 3.1 beside the wheel's) may read
    # POCL_CACHE_DIR when its library loads, not when the platforms are listed
    configure_pocl_cache()
    try:
        cl = import_pyopencl()  # pytools' cache under difftex's (difftex.thirdparty)
    except ImportError as exc:  # pragma: no cover - pyopencl is a dependency
        _state.platform_error = f"pyopencl is not importable ({exc})"
        return []
    try:
        platforms = cl.get_platforms()
    except Exception as exc:  # cl.LogicError (PLATFORM_NOT_FOUND_KHR), RuntimeError, ...
        _state.platform_error = f"no OpenCL platform ({' '.join(str(exc).split())})"
        return []
    listing = [(p, _devices(p)) for p in platforms]
    if not any(devs for _, devs in listing):
        _state.platform_error = "no OpenCL platform with a device"
        return []
    _state.platforms = listing
    return listing


def _devices(platform) -> list:
    try:
        return list(platform.get_devices())
    except Exception:  # CL_DEVICE_NOT_FOUND on a platform without devices
        return []


def _kind(device) -> str:
    import pyopencl as cl

    for name in ("gpu", "cpu", "accelerator"):
        if device.type & getattr(cl.device_type, name.upper()):
            return name
    return "other"


def _describe(platform, device) -> str:
    return (
        f"{platform.name.strip()} / {device.name.strip()} "
        f"({_kind(device)}, driver {device.driver_version.strip()})"
    )


def _match_text(platform, device) -> str:
    return f"{platform.name} / {platform.vendor} / {device.name} / {platform.version}".lower()


def list_devices() -> list[str]:
    """``"P:D  description"`` for every device, in the numbering that device specs use."""
    return [
        f"{p}:{d}  {_describe(plat, dev)}"
        for p, (plat, devs) in enumerate(_load_platforms())
        for d, dev in enumerate(devs)
    ]


class _NoDevice(Exception):
    pass


def _candidates(spec: str | None) -> list[tuple[int, int]]:
    """Indices of the devices ``spec`` names (see the module doc), best first; raises
    _NoDevice(reason) when it names none."""
    if spec is None:
        spec = os.environ.get(ENV_DEVICE) or None
    if spec is not None and spec.strip().lower() in DISABLED_SPECS:
        raise _NoDevice(f"OpenCL is switched off (device {spec!r})")
    listing = _load_platforms()
    if not listing:
        raise _NoDevice(_state.platform_error or "no OpenCL platform")
    flat = [(p, d, dev) for p, (_, devs) in enumerate(listing) for d, dev in enumerate(devs)]
    if spec is None or not spec.strip():
        return _by_preference(flat)
    text = spec.strip()
    head, sep, tail = text.partition(":")
    if head.isdigit() and (not sep or tail.isdigit()):
        p = int(head)
        chosen = [(pp, d, dev) for pp, d, dev in flat if pp == p and (not sep or d == int(tail))]
    else:
        wanted = text.lower()
        if wanted in ("gpu", "cpu", "accelerator"):
            chosen = [x for x in flat if _kind(x[2]) == wanted]
        else:
            chosen = [
                (p, d, dev) for p, d, dev in flat if wanted in _match_text(listing[p][0], dev)
            ]
    if chosen:
        return _by_preference(chosen)
    raise _NoDevice(f"no OpenCL device matches {spec!r} (available: {'; '.join(list_devices())})")


def _by_preference(devices: list[tuple[int, int, Any]]) -> list[tuple[int, int]]:
    """GPUs first, then accelerators, then the rest, each group in listing order."""
    import pyopencl as cl

    def rank(entry):
        dev = entry[2]
        return (
            0
            if dev.type & cl.device_type.GPU
            else 1
            if dev.type & cl.device_type.ACCELERATOR
            else 2
        )

    return [(p, d) for p, d, _ in sorted(devices, key=rank)]


#: built once on every device before a stage may use it: a driver that lists a device but cannot
#: compile for it (PoCL 3.0's LLVM 14 on a CPU it does not know: "unknown target CPU 'generic'")
#: then counts as no device, and the next candidate or the reference path runs instead
PROBE_KERNEL = "__kernel void difftex_probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"


def _open(index: tuple[int, int]) -> OpenCLContext | None:
    """The context on device ``index``, opened and probed once per process; None (and the
    reason in ``_state.context_errors``) when the device cannot be opened or compile for."""
    found = _state.contexts.get(index)
    if found is not None or index in _state.context_errors:
        return found
    import pyopencl as cl

    plat, devs = _state.platforms[index[0]]
    dev = devs[index[1]]
    try:
        context = cl.Context([dev])
        queue = cl.CommandQueue(context)
    except cl.Error as exc:  # a driver that lists a device it cannot open
        _state.context_errors[index] = (
            f"cannot open {_describe(plat, dev)} ({' '.join(str(exc).split())})"
        )
        return None
    try:
        cl.Program(context, PROBE_KERNEL).build(
            options=list(BASE_OPTIONS), cache_dir=pyopencl_cache_dir()
        )
    except Exception as exc:  # cl.RuntimeError with the build log
        _state.context_errors[index] = (
            f"{_describe(plat, dev)} cannot compile kernels ({_build_error(exc)}); "
            "another OpenCL driver (e.g. Debian's pocl-opencl-icd) fixes this"
        )
        return None
    found = OpenCLContext(context, queue, dev, _describe(plat, dev), index)
    _state.contexts[index] = found
    return found


def _build_error(exc: Exception) -> str:
    """The first ``error:`` line of a build log, else the exception's first line."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for line in lines:
        if line.lower().startswith("error"):
            return line
    return lines[0] if lines else type(exc).__name__


def get_context(device: str | None = None) -> OpenCLContext | None:
    """The context for ``device`` (see the module doc), created once per process; None if there
    is no such device or none of those it names can compile kernels (:func:`no_device_reason`
    says why). Of several matching devices the first usable one in preference order is taken."""
    try:
        indices = _candidates(device)
    except _NoDevice:
        return None
    for index in indices:
        found = _open(index)
        if found is not None:
            return found
    return None


def no_device_reason(device: str | None = None) -> str | None:
    """Why :func:`get_context` gives None for ``device``, or None if it gives a context."""
    try:
        indices = _candidates(device)
    except _NoDevice as exc:
        return str(exc)
    if any(index in _state.contexts for index in indices):
        return None
    reasons = [_state.context_errors[i] for i in indices if i in _state.context_errors]
    return "; ".join(dict.fromkeys(reasons)) or None


def mark_used(ocl: OpenCLContext) -> None:
    """Note that a stage ran kernels on ``ocl`` (for :func:`used_device`)."""
    if ocl.description not in _state.used:
        _state.used.append(ocl.description)


def used_device() -> str | None:
    """The device(s) OpenCL stages ran on in this process ("; "-joined), None if none ran."""
    return "; ".join(_state.used) or None


def device_description(device: str | None = None) -> str:
    """For ``report.json`` ``versions.opencl_device``: the device that ran this process's kernels,
    else the one ``device`` would choose, else ``"none (reason)"``."""
    used = used_device()
    if used:
        return used
    ocl = get_context(device)
    return ocl.description if ocl is not None else f"none ({no_device_reason(device)})"


def kernel_source(package: str, name: str, folder: str = "kernels") -> str:
    """The text of ``<package>/<folder>/<name>``; a plugin passes its own package name
    (``__package__``), so this works for built-in and third-party plugins, installed or not."""
    return importlib.resources.files(package).joinpath(folder, name).read_text(encoding="utf-8")


def build_program(ocl: OpenCLContext, source: str | Path, options: Sequence[str] = ()):
    """``source`` (kernel text, or a path to a .cl file) built for ``ocl``, once per process.

    Cached by (device, sha256 of the source, options); ``-cl-std=CL1.2`` is always added. On
    PoCL a second process also skips the compile through PoCL's disk cache (module doc).
    A compile error is a bug in the kernel and raises pyopencl's RuntimeError with the log.
    """
    import pyopencl as cl

    text = Path(source).read_text(encoding="utf-8") if isinstance(source, Path) else source
    opts = tuple(BASE_OPTIONS) + tuple(str(o) for o in options)
    key = (ocl.index, hashlib.sha256(text.encode()).hexdigest(), opts)
    program = _state.programs.get(key)
    if program is None:
        start = time.perf_counter()
        program = cl.Program(ocl.context, text).build(
            options=list(opts), cache_dir=pyopencl_cache_dir()
        )
        _state.build_seconds[key] = time.perf_counter() - start
        _state.programs[key] = program
    return program


def get_kernel(program, name: str):
    """``cl.Kernel(program, name)``, created once per program (``program.name`` makes a new
    kernel object on every access, which pyopencl warns is expensive)."""
    import pyopencl as cl

    key = (id(program), name)
    kernel = _state.kernels.get(key)
    if kernel is None:
        kernel = _state.kernels[key] = (cl.Kernel(program, name), program)
    return kernel[0]


def input_buffer(ocl: OpenCLContext, array):
    """A read-only buffer with ``array``'s contents.

    On a CPU device it is the array's own memory (``CL_MEM_USE_HOST_PTR``: no copy; keep the
    array alive and unchanged until the kernels that read it have finished); on other devices
    a copy.
    """
    import pyopencl as cl

    flags = cl.mem_flags.READ_ONLY
    flags |= cl.mem_flags.USE_HOST_PTR if ocl.is_cpu else cl.mem_flags.COPY_HOST_PTR
    return cl.Buffer(ocl.context, flags, hostbuf=np.ascontiguousarray(array))


def output_buffer(ocl: OpenCLContext, array):
    """A write-only buffer for a result that :func:`fetch` then puts into ``array`` (on a CPU
    device the array's own memory, so fetching copies nothing)."""
    import pyopencl as cl

    if ocl.is_cpu and array.flags.c_contiguous:
        return cl.Buffer(
            ocl.context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=array
        )
    return cl.Buffer(ocl.context, cl.mem_flags.WRITE_ONLY, array.nbytes)


def fetch(ocl: OpenCLContext, buffer, array) -> None:
    """Wait for the queue and make ``array`` hold ``buffer``'s contents (made by
    :func:`output_buffer` for that array, or any buffer of its size)."""
    import pyopencl as cl

    if (
        buffer.flags & cl.mem_flags.USE_HOST_PTR
        and buffer.hostbuf is not None
        and np.asarray(buffer.hostbuf).ctypes.data == array.ctypes.data
    ):
        mapped, _ = cl.enqueue_map_buffer(
            ocl.queue, buffer, cl.map_flags.READ, 0, array.shape, array.dtype, is_blocking=True
        )
        mapped.base.release()  # a map of host memory is that memory: nothing to copy
        ocl.queue.finish()
    else:
        cl.enqueue_copy(ocl.queue, array, buffer)


def build_seconds() -> dict[str, float]:
    """Seconds each program build took in this process, keyed by a short source hash."""
    return {f"{k[1][:12]}{' '.join(k[2][1:])}".strip(): v for k, v in _state.build_seconds.items()}


def cache_context(stage_cls, params: dict) -> dict:
    """``{"opencl_device": description or None}`` for a stage class that declares
    :data:`DEVICE_PARAM` (the device it would run on with ``params``; None: its reference path),
    ``{}`` for any other stage (:meth:`difftex.stage.Stage.cache_context`)."""
    if DEVICE_PARAM not in getattr(stage_cls, "params", ()):
        return {}
    ocl = get_context(params.get("device"))
    return {"opencl_device": ocl.description if ocl is not None else None}


def context_for_stage(ctx, path: str | Path | None = None) -> OpenCLContext | None:
    """The OpenCL context an OpenCL stage should use, honouring its ``device``/``strict`` params.

    Without a device: raises :class:`StageError` (naming ``path``) if ``ctx.params["strict"]``,
    else warns once through ``ctx.warn`` and returns None so the stage runs its reference path.
    Records the device (or the reason) in ``ctx.record["opencl_device"]``.
    """
    spec = ctx.params.get("device")
    ocl = get_context(spec)
    if ocl is not None:
        mark_used(ocl)
        ctx.record["opencl_device"] = ocl.description
        return ocl
    reason = no_device_reason(spec)
    if ctx.params.get("strict", False):
        raise StageError(
            f"{ctx.stage_id}: no OpenCL device: {reason}",
            path,
            fix="install pyopencl[pocl] or a GPU driver, choose another device with "
            f"the 'device' parameter or {ENV_DEVICE}, or set strict: false "
            "to use the reference implementation",
        )
    ctx.record["opencl_device"] = None
    ctx.record["opencl_fallback"] = reason
    ctx.warn(f"no OpenCL device ({reason}); using the reference implementation")
    return None
