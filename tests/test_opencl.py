"""The OpenCL helper: one device choice, programs built once, a fallback when there is no
platform, and PoCL's kernel cache inside difftex's cache dir."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from helpers import DOUBLE

from difftex import opencl
from difftex.errors import StageError
from difftex.stage import StageContext

cl = pytest.importorskip("pyopencl")

COPY_TWICE = (
    "__kernel void copy_twice(__global const float *a, __global float *b) "
    "{ b[get_global_id(0)] = 2.0f * a[get_global_id(0)]; }"
)


@pytest.fixture
def no_platform(monkeypatch):
    """pyopencl as on a machine without any OpenCL driver (the ICD loader finds nothing)."""

    def missing():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", missing)
    monkeypatch.delenv(opencl.ENV_DEVICE, raising=False)


@pytest.fixture
def fresh(monkeypatch):
    """A clean helper state with no device chosen by the environment."""
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.delenv(opencl.ENV_DEVICE, raising=False)


@pytest.fixture
def device(fresh):
    """The usable device (a clean helper state); skips where none can compile kernels."""
    ocl = opencl.get_context()
    if ocl is None:
        pytest.skip(opencl.no_device_reason())
    return ocl


def stage_ctx(**params) -> StageContext:
    return StageContext("composite", params={"device": None, "strict": False} | params)


def test_pocl_device_is_found_and_shared(device):
    ocl = device
    assert opencl.get_context() is ocl
    assert opencl.get_context("{}:{}".format(*ocl.index)) is ocl
    assert any(ocl.description.split(" / ")[0] in line for line in opencl.list_devices())
    assert opencl.no_device_reason() is None


def test_device_specs_select_by_index_kind_and_name(device):
    p, d = device.index
    assert f"{p}:{d}" in [line.split()[0] for line in opencl.list_devices()]
    assert opencl.get_context(f"{p}:{d}") is device
    assert opencl.get_context(str(p)).index[0] == p
    cpu = opencl.get_context("cpu")
    if cpu is not None:
        assert cpu.is_cpu
    name = device.device.name.split()[0]
    assert opencl.get_context(name.upper()) is not None


def test_unknown_device_gives_no_context_and_lists_the_choices(fresh):
    assert opencl.get_context("no-such-device-xyz") is None
    reason = opencl.no_device_reason("no-such-device-xyz")
    assert "no-such-device-xyz" in reason and "0:0" in reason
    assert opencl.get_context("7:3") is None


def test_environment_variable_switches_opencl_off(device, monkeypatch):
    monkeypatch.setenv(opencl.ENV_DEVICE, "none")
    assert opencl.get_context() is None
    assert "switched off" in opencl.no_device_reason()
    # an explicit device argument wins over the environment
    assert opencl.get_context("{}:{}".format(*device.index)) is device


def test_programs_are_built_once_per_source_and_options(device):
    ocl = device
    a = opencl.build_program(ocl, DOUBLE)
    assert opencl.build_program(ocl, DOUBLE) is a
    b = opencl.build_program(ocl, DOUBLE, ["-DUNUSED=1"])
    assert b is not a
    assert len(opencl.build_seconds()) == 2
    kernel = opencl.get_kernel(a, "twice")
    assert opencl.get_kernel(a, "twice") is kernel
    data = np.arange(64, dtype=np.float32)
    buf = cl.Buffer(ocl.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=data)
    kernel(ocl.queue, (64,), None, buf)
    out = np.empty_like(data)
    cl.enqueue_copy(ocl.queue, out, buf)
    np.testing.assert_array_equal(out, 2 * data)


def test_kernel_source_reads_the_plugins_kernel_folder():
    text = opencl.kernel_source("difftex.plugins.composite", "composite_min.cl")
    assert "__kernel void min_update" in text


def test_used_device_names_the_device_for_the_report(device):
    assert opencl.used_device() is None
    ctx = stage_ctx()
    ocl = opencl.context_for_stage(ctx)
    assert ocl is not None
    assert ctx.record["opencl_device"] == ocl.description == opencl.used_device()
    assert opencl.device_description() == ocl.description
    assert ctx.warnings == []


def test_no_platform_gives_none_with_a_reason(no_platform):
    assert opencl.get_context() is None
    assert "no OpenCL platform" in opencl.no_device_reason()
    assert opencl.device_description().startswith("none (no OpenCL platform")


def test_no_platform_falls_back_with_one_warning(no_platform):
    ctx = stage_ctx()
    assert opencl.context_for_stage(ctx) is None
    assert len(ctx.warnings) == 1 and "reference implementation" in ctx.warnings[0]
    assert ctx.record["opencl_device"] is None
    assert "PLATFORM_NOT_FOUND" in ctx.record["opencl_fallback"]


def test_no_platform_with_strict_is_a_stage_error_with_a_fix(no_platform, tmp_path):
    ctx = stage_ctx(strict=True)
    with pytest.raises(StageError) as info:
        opencl.context_for_stage(ctx, tmp_path / "capture.yaml")
    assert info.value.path == str(tmp_path / "capture.yaml")
    assert "strict: false" in info.value.fix
    assert "\n" not in str(info.value)


def test_a_device_that_cannot_compile_is_no_device(fresh):
    """A driver that lists a device but fails every build (PoCL 3.0's LLVM 14 on a CPU it does
    not know) is caught by the probe kernel: the stage falls back with the build error named."""
    if opencl.get_context() is None:
        pytest.skip(opencl.no_device_reason())
    opencl._state = opencl._State()
    opencl.PROBE_KERNEL, probe = "__kernel void broken(", opencl.PROBE_KERNEL
    try:
        assert opencl.get_context() is None
        reason = opencl.no_device_reason()
        assert "cannot compile kernels" in reason and "error" in reason.lower(), reason
        assert "pocl-opencl-icd" in reason
        ctx = stage_ctx()
        assert opencl.context_for_stage(ctx) is None
        assert len(ctx.warnings) == 1 and "cannot compile kernels" in ctx.warnings[0]
        assert ctx.record["opencl_fallback"] == reason
    finally:
        opencl.PROBE_KERNEL = probe


def test_the_next_device_is_taken_when_the_first_cannot_compile(fresh, monkeypatch):
    ocl = opencl.get_context()
    if ocl is None:
        pytest.skip(opencl.no_device_reason())
    plat, devs = opencl._state.platforms[ocl.index[0]]
    listed = [(plat, [devs[ocl.index[1]], devs[ocl.index[1]]])]  # the one device, twice
    monkeypatch.setattr(opencl, "_state", opencl._State())
    opencl._state.platforms = listed
    real_program, probes = cl.Program, []

    def failing_first(context, text):
        if text == opencl.PROBE_KERNEL:
            probes.append(context)
            if len(probes) == 1:
                raise cl.RuntimeError(
                    "clBuildProgram failed\n\nerror: unknown target CPU 'generic'"
                )
        return real_program(context, text)

    monkeypatch.setattr(cl, "Program", failing_first)
    second = opencl.get_context()
    assert second is not None and second.index == (0, 1)
    assert len(probes) == 2 and opencl.no_device_reason() is None
    assert "unknown target CPU 'generic'" in opencl._state.context_errors[(0, 0)]
    assert opencl.get_context("0:0") is None
    assert "unknown target CPU" in opencl.no_device_reason("0:0")


def test_empty_platform_list_is_no_platform(monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    monkeypatch.delenv(opencl.ENV_DEVICE, raising=False)
    assert opencl.get_context() is None
    assert "no OpenCL platform" in opencl.no_device_reason()


def test_pocl_cache_goes_into_difftex_cache_dir_unless_set(monkeypatch, tmp_path):
    for name in ("POCL_CACHE_DIR", "POCL_KERNEL_CACHE"):  # restored at teardown (set, then deleted)
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    assert opencl.configure_pocl_cache() == str(tmp_path / "cache" / "pocl")
    assert os.environ["POCL_CACHE_DIR"] == str(tmp_path / "cache" / "pocl")
    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path / "mine"))
    assert opencl.configure_pocl_cache() == str(tmp_path / "mine")


def test_a_fresh_process_fills_the_pocl_cache_in_difftex_cache_dir(tmp_path):
    """In a new process the variable is set before PoCL loads, so the compiled kernel lands in
    DIFFTEX_CACHE_DIR/pocl (only meaningful on PoCL)."""
    if opencl.get_context() is None:
        pytest.skip(opencl.no_device_reason())
    script = textwrap.dedent(f"""
        import numpy as np, pyopencl as cl
        from difftex import opencl
        ocl = opencl.get_context()
        print(ocl.description)
        buf = cl.Buffer(ocl.context, cl.mem_flags.READ_WRITE, 256)
        k = opencl.get_kernel(opencl.build_program(ocl, {DOUBLE!r}), "twice")
        k(ocl.queue, (64,), None, buf)
        ocl.queue.finish()
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("POCL_CACHE_DIR", opencl.ENV_DEVICE)}
    env["DIFFTEX_CACHE_DIR"] = str(tmp_path)
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    if "Portable Computing Language" not in done.stdout:
        pytest.skip("the default device is not PoCL")
    files = [p for p in (tmp_path / "pocl").rglob("*") if p.is_file()]
    assert any(p.suffix == ".so" for p in files), files


def test_input_and_output_buffers_round_trip(device):
    ocl = device
    kernel = opencl.get_kernel(opencl.build_program(ocl, COPY_TWICE), "copy_twice")
    data = np.arange(100, dtype=np.float32)
    src = opencl.input_buffer(ocl, data)
    out = np.zeros_like(data)
    dst = opencl.output_buffer(ocl, out)
    kernel(ocl.queue, (100,), None, src, dst)
    opencl.fetch(ocl, dst, out)
    np.testing.assert_array_equal(out, 2 * data)
    other = np.zeros_like(data)  # a different array: fetch copies
    opencl.fetch(ocl, dst, other)
    np.testing.assert_array_equal(other, 2 * data)


def test_cache_keys_name_the_device_of_opencl_stages_only(fresh, monkeypatch):
    """A result computed on the OpenCL device is not reused on the reference path (or another
    device), and stages without OpenCL are keyed as before."""
    from difftex.plugins.composite.minimum import MinCompositor
    from difftex.plugins.composite.minimum_opencl import MinOpenclCompositor

    params = MinOpenclCompositor.defaults()
    on_device = MinOpenclCompositor.cache_context(params)
    if opencl.get_context() is None:
        pytest.skip(opencl.no_device_reason())
    assert on_device == {"opencl_device": opencl.get_context().description}
    assert MinOpenclCompositor.cache_context(params | {"device": "none"}) == {"opencl_device": None}
    assert MinCompositor.cache_context(MinCompositor.defaults()) == {}


def test_a_run_on_the_reference_path_does_not_reuse_device_results(
    sim_capture, tmp_path, monkeypatch
):
    import json
    from pathlib import Path

    import difftex

    pipeline = Path(__file__).resolve().parents[1] / "pipelines" / "default.yaml"
    if opencl.get_context() is None:
        pytest.skip(opencl.no_device_reason())
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    difftex.run(pipeline, capture=sim_capture, out=tmp_path / "a", debug=False)
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setenv(opencl.ENV_DEVICE, "none")
    difftex.run(pipeline, capture=sim_capture, out=tmp_path / "b", debug=False)
    stages = json.loads((tmp_path / "b" / "report.json").read_text())["stages"]
    cached = {s["id"]: s["cached"] for s in stages}
    assert cached["select"] and cached["align"] and cached["score"], cached
    assert not cached["composite"] and not cached["fit"] and not cached["reproject"], cached
