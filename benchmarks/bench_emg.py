"""Benchmark the EMG envelope kernel against the numpy reference (not a test).

    python benchmarks/bench_emg.py                      # 640x480, 29 frames, 3 channels
    python benchmarks/bench_emg.py --width 320 --height 240 --runs 3
    python benchmarks/bench_emg.py --precision both     # the kernel in double and in float

Prints, measured in this run on this machine: the numpy reference
(:func:`difftex.plugins.composite.emg.emg_envelope`, one run: it takes tens of seconds)
and the kernel (:func:`difftex.plugins.composite.robust_opencl.emg_envelope_opencl`, best of
``--runs``
after a warm-up launch that builds the program), their ratio (reference / kernel: how many
times faster the kernel is) and the largest difference of the results (linear). The stack is
synthetic and seeded: noise, exponential glare, dark outliers, invalid samples and weights,
as ``emg_composite`` passes them. The machine may be shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

import numpy as np


def synthetic_stack(n: int, h: int, w: int, c: int = 3, seed: int = 0):
    """(stack, valid, sigma, glare, start, weights) float32/bool, as emg_composite builds."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    diffuse = rng.uniform(0.01, 0.7, (h, w, c)).astype(f32)
    sigma = rng.uniform(0.002, 0.012, (n, h, w, c)).astype(f32)
    glare = (0.006 * rng.uniform(0.3, 2.0, (h, w, c))).astype(f32)
    stack = (
        diffuse[None]
        + rng.exponential(1.0, (n, h, w, c)).astype(f32) * glare[None]
        + sigma * rng.standard_normal((n, h, w, c), dtype=f32)
    )
    dark = rng.random((n, h, w)) < 0.03
    stack[dark] -= f32(0.2)
    valid = rng.random((n, h, w)) >= 0.1
    weights = rng.uniform(0.05, 1.0, (n, h, w)).astype(f32)
    lowest = np.where(valid[..., None], stack, np.inf).min(axis=0)
    start = np.where(np.isfinite(lowest), lowest, 0.0).astype(f32)
    return stack.astype(f32), valid, sigma, glare, start, weights


def timed(fn, runs: int):
    best, result = float("inf"), None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=29)
    parser.add_argument("--runs", type=int, default=2, help="kernel runs (best is printed)")
    parser.add_argument(
        "--precision",
        choices=("auto", "double", "float", "both"),
        default="auto",
        help="kernel arithmetic (auto: double if supported)",
    )
    args = parser.parse_args()

    from difftex import opencl
    from difftex.plugins.composite.emg import emg_envelope
    from difftex.plugins.composite.robust_opencl import emg_envelope_opencl, has_fp64

    ocl = opencl.get_context()
    if ocl is None:
        raise SystemExit(f"no OpenCL device: {opencl.no_device_reason()}")
    data = synthetic_stack(args.frames, args.height, args.width)
    shape = f"{args.width}x{args.height}x{args.frames}x3"
    print(f"device: {ocl.description}")
    print(f"stack {shape}, load average {os.getloadavg()[0]:.2f}")
    if args.precision == "both":
        choices = [True, False] if has_fp64(ocl) else [False]
    elif args.precision == "auto":
        choices = [has_fp64(ocl)]
    else:
        choices = [args.precision == "double"]
    kernels = {}
    for use_double in choices:
        emg_envelope_opencl(ocl, *data, use_double=use_double)  # build and first launch
        kernels[use_double] = timed(
            partial(emg_envelope_opencl, ocl, *data, use_double=use_double), args.runs
        )
    ref_s, ref = timed(lambda: emg_envelope(*data), 1)
    print(f"numpy reference emg_envelope: {ref_s:8.3f} s")
    for use_double, (kernel_s, got) in kernels.items():
        name = "double" if use_double else "float"
        print(
            f"OpenCL kernel ({name:6s}):      {kernel_s:8.3f} s   "
            f"ratio {ref_s / kernel_s:5.1f}x   max |diff| {np.abs(got - ref).max():.3g}"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
