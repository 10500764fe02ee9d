"""Benchmark the OpenCL kernels against their numpy/OpenCV references (not a test).

    python benchmarks/bench_kernels.py                 # everything (a few minutes)
    python benchmarks/bench_kernels.py --quick         # 1280x960 only, fewer repeats
    python benchmarks/bench_kernels.py --only build    # one section: build, compositor, reprojector
    python benchmarks/bench_kernels.py --only reprojector --runs 3   # ratios of 3 runs

Prints, each figure measured in this run on this machine (timings as the best of a few repeats,
ratio = kernel / reference, below 1 means the kernel is faster):

- build: in fresh processes with an empty PoCL kernel cache and then with the cache the first
  one filled: context creation, program build, first launch (PoCL compiles again per work-group
  size at the first launch) and a warm launch;
- compositor: fused warp+min (``compositor.min_opencl``) against warp_to_reference + running
  minimum (``compositor.min``'s path), frames already decoded (both start from the stored uint8
  frame; the reference converts it to float as ``capture.load`` does), at 1280x960 and
  4032x3024 for 6 and 30 frames, with each side's peak extra resident memory measured in a
  process of its own (on a CPU device the device buffers are host memory, so they count);
- reprojector: ``reprojector.opencl`` (both footprints) against ``reprojector.warp`` (OpenCV
  warp at the supersampling factor, INTER_AREA down: the same anti-aliasing as the kernel's
  default), linear, cubic and Lanczos, at the default texture size and at a quarter of it on a
  fine pattern, with each result's aliasing (RMS against the pattern's flat area average);
  short cases repeat until each side ran a second, and ``--runs N`` repeats the section and
  lists every run's ratio with the load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

SIZES = {"1280x960": (1280, 960), "4032x3024": (4032, 3024)}
FRAME_COUNTS = (6, 30)
DISTINCT_FRAMES = 6  # frames held in memory; more frames reuse them with other homographies


def rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def reset_peak_rss() -> None:
    """Start the peak (VmHWM) afresh from the current RSS (Linux 4.0+), so set-up costs do not
    count; without /proc the peak since process start is used. Free heap memory goes back to
    the system first (glibc ``malloc_trim``), or later allocations would reuse pages that are
    already resident and look free of cost."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def peak_rss_bytes() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


# ------------------------------------------------------------------------------ workloads


def synthetic_frames(width: int, height: int, count: int, seed: int = 0):
    """``DISTINCT_FRAMES`` uint8 frames of a smooth texture and ``count`` homographies
    (frame -> reference: shifts of ~1 %, small rotation, scale and perspective)."""
    rng = np.random.default_rng(seed)
    small = rng.random((height // 8, width // 8, 3)).astype(np.float32)
    base = cv2.resize(
        cv2.GaussianBlur(small, (0, 0), 1.0), (width, height), interpolation=cv2.INTER_CUBIC
    )
    base = np.clip((base - base.min()) / (base.max() - base.min()), 0, 1)
    frames = []
    for _ in range(DISTINCT_FRAMES):
        A = np.eye(3)
        A[:2, 2] = rng.normal(0, 0.01 * width, 2)
        frames.append(
            np.rint(
                255 * cv2.warpPerspective(base, A, (width, height), borderMode=cv2.BORDER_REFLECT)
            ).astype(np.uint8)
        )
    homographies = []
    for _ in range(count):
        A = np.eye(3)
        A[:2, :2] += rng.normal(0, 0.02, (2, 2))
        A[:2, 2] = rng.normal(0, 0.01 * width, 2)
        A[2, :2] = rng.normal(0, 0.02 / width, 2)
        homographies.append(A)
    return frames, homographies


def composite_reference(frames, homographies, size):
    from difftex.geometry import warp_to_reference
    from difftex.imageio import to_float
    from difftex.plugins.composite.minimum import composite_min

    return composite_min(
        warp_to_reference(to_float(frames[k % len(frames)]), H, size)
        for k, H in enumerate(homographies)
    )


def composite_kernel(ocl, frames, homographies, size):
    from difftex.plugins.composite.minimum_opencl import FusedMinimum

    acc = FusedMinimum(ocl, *size)
    for k, H in enumerate(homographies):
        acc.add(frames[k % len(frames)], H)
    return acc.result()


def compositor_worker(args) -> dict:
    """Peak memory of one side for one size and frame count, in a process of its own."""
    from difftex import opencl

    size = SIZES[args.size]
    frames, homographies = synthetic_frames(*size, args.frames)
    ocl = opencl.get_context()
    if args.side == "kernel":
        composite_kernel(ocl, frames[:1], homographies[:1], (64, 48))  # build + first launch
        run = lambda: composite_kernel(ocl, frames, homographies, size)  # noqa: E731
    else:
        run = lambda: composite_reference(frames, homographies, size)  # noqa: E731
    reset_peak_rss()
    before = rss_bytes()
    run()
    return {
        "peak_extra_mb": (peak_rss_bytes() - before) / 2**20,
        "device": ocl.description if ocl else None,
    }


def compositor_timing(ocl, size, count: int, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` seconds (reference, kernel), the two runs interleaved so that the
    load of a shared machine affects both alike."""
    frames, homographies = synthetic_frames(*size, count)
    composite_kernel(ocl, frames[:1], homographies[:1], (64, 48))  # build + first launch
    ref = ker = float("inf")
    for _ in range(repeats):
        ref = min(ref, best_of(lambda: composite_reference(frames, homographies, size), 1)[0])
        ker = min(ker, best_of(lambda: composite_kernel(ocl, frames, homographies, size), 1)[0])
    return ref, ker


def compositor_parity(size, count=6) -> tuple[float, float]:
    """(largest difference in 8-bit levels away from any frame's coverage rim, fraction of rim
    pixels more than 1 level off). On a rim a frame's sample touches its border by less than
    float32 resolves at this image width, so OpenCV and the kernel may disagree whether that
    frame counts there."""
    from difftex import opencl
    from difftex.geometry import warp_to_reference

    frames, homographies = synthetic_frames(*size, count, seed=1)
    ocl = opencl.get_context()
    a, _ = composite_kernel(ocl, frames, homographies, size)
    b, vb = composite_reference(frames, homographies, size)
    square = np.ones((3, 3), np.uint8)
    rim = np.zeros(vb.shape, dtype=bool)
    for k, H in enumerate(homographies):
        _, v = warp_to_reference(np.zeros(frames[k % len(frames)].shape[:2], np.float32), H, size)
        v = v.astype(np.uint8)
        rim |= cv2.dilate(v, square).astype(bool) & ~cv2.erode(v, square).astype(bool)
    inner = cv2.erode(vb.astype(np.uint8), square).astype(bool)
    diff = np.abs(a - b).max(axis=2) * 255
    return float(diff[inner & ~rim].max()), float((diff[inner & rim] > 1).mean())


# ------------------------------------------------------------------------------ build timing

BUILD_SCRIPT = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
from difftex import opencl
from difftex.plugins.composite import minimum_opencl as opencl_compositor
from difftex.plugins.reproject import warp_opencl as opencl_reprojector
t1 = time.perf_counter()
ocl = opencl.get_context()
t2 = time.perf_counter()
src = opencl.kernel_source("difftex.plugins.composite", "composite_min.cl")
opencl.build_program(ocl, src, ("-DPIXEL=uchar", "-DSCALE=" + float(np.float32(1/255)).hex() + "f"))
rsrc = opencl.kernel_source("difftex.plugins.reproject", "reproject.cl")
opencl.build_program(ocl, rsrc, ("-DINTERP=1",))
t3 = time.perf_counter()
frame = np.zeros((960, 1280, 3), np.uint8)
acc = opencl_compositor.FusedMinimum(ocl, 1280, 960); acc.add(frame, np.eye(3)); acc.result()
img = np.zeros((960, 1280, 3), np.float32)
corners = [[100, 100], [1100, 120], [1080, 860], [90, 850]]
opencl_reprojector.reproject_opencl(ocl, img, corners, (1000, 750), "cubic")
t4 = time.perf_counter()
acc = opencl_compositor.FusedMinimum(ocl, 1280, 960); acc.add(frame, np.eye(3)); acc.result()
opencl_reprojector.reproject_opencl(ocl, img, corners, (1000, 750), "cubic")
t5 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "context": t2 - t1, "build": t3 - t2,
                  "first_launch": t4 - t3, "warm_launch": t5 - t4,
                  "device": ocl.description}))
"""


def build_section() -> None:
    print("\n== first-call build time and PoCL's kernel cache (fresh processes) ==")
    with tempfile.TemporaryDirectory(prefix="difftex-pocl-") as cache:
        env = dict(os.environ, POCL_CACHE_DIR=cache)
        for label in ("empty PoCL cache", "second process, warm cache"):
            done = subprocess.run(
                [sys.executable, "-c", BUILD_SCRIPT],
                env=env,
                text=True,
                capture_output=True,
                timeout=600,
            )
            if done.returncode:
                print(done.stderr)
                return
            r = json.loads(done.stdout.strip().splitlines()[-1])
            print(
                f"{label:28s} context {r['context']:.2f} s  build both programs "
                f"{r['build']:.2f} s  first launches {r['first_launch']:.2f} s  "
                f"warm launches {r['warm_launch']:.3f} s   [{r['device']}]"
            )


# ------------------------------------------------------------------------------ sections


def run_worker(side: str, size: str, frames: int, repeats: int) -> dict:
    done = subprocess.run(
        [sys.executable, __file__, "--worker", side, size, str(frames), str(repeats)],
        text=True,
        capture_output=True,
        timeout=1800,
    )
    if done.returncode:
        raise RuntimeError(done.stderr)
    return json.loads(done.stdout.strip().splitlines()[-1])


def compositor_section(sizes, repeats: int) -> None:
    from difftex import opencl

    ocl = opencl.get_context()
    print("\n== compositor: fused warp+min kernel vs warp_to_reference + running minimum ==")
    print(
        f"{'size':>10s} {'frames':>6s} {'reference s':>12s} {'kernel s':>9s} {'ratio':>6s} "
        f"{'ref peak MB':>12s} {'kernel peak MB':>15s}"
    )
    for size in sizes:
        for count in FRAME_COUNTS:
            t_ref, t_ker = compositor_timing(ocl, SIZES[size], count, repeats)
            ref = run_worker("reference", size, count, 1)
            ker = run_worker("kernel", size, count, 1)
            print(
                f"{size:>10s} {count:6d} {t_ref:12.3f} {t_ker:9.3f} {t_ker / t_ref:6.2f} "
                f"{ref['peak_extra_mb']:12.0f} {ker['peak_extra_mb']:15.0f}"
            )
    print(
        f"(device: {ocl.description}; frames already decoded, {DISTINCT_FRAMES} of them shared "
        f"by all homographies; peak = extra resident memory during one call, measured in a "
        f"process of its own, the frames excluded)"
    )
    for name in sizes:
        worst, rim_off = compositor_parity(SIZES[name])
        print(
            f"parity {name}: largest difference to the reference {worst:.4f} levels (8-bit) "
            f"away from the 1-px rims of the frames' coverage; on the rims "
            f"{100 * rim_off:.3f} % of pixels differ by more than 1 level"
        )


def stripes(width: int, height: int) -> np.ndarray:
    """A fine diagonal pattern (period 2.3 px) whose area average is a flat 0.5: aliasing
    shows up as RMS error against 0.5."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    s = 0.5 + 0.5 * np.sin(2 * np.pi * (xs + 0.37 * ys) / 2.3)
    return np.repeat(s[..., None], 3, axis=2).astype(np.float32)


#: each timed side of a reprojector case runs at least this long in total (short cases repeat
#: more often, so that a moment of load on the shared machine cannot decide their ratio)
REPROJECT_MIN_SECONDS = 1.0
REPROJECT_MAX_ROUNDS = 40


def reprojector_cases(sizes):
    """(image size name, label, image, corners, texture size, pattern) of every timed case: a
    smooth image at the default texture size (supersampled 2x by the reference) and fine stripes
    at a quarter of it (5x)."""
    from difftex.plugins.reproject import warp as ref

    for name in sizes:
        width, height = SIZES[name]
        rng = np.random.default_rng(2)
        image = cv2.GaussianBlur(rng.random((height, width, 3)).astype(np.float32), (0, 0), 2)
        corners = np.array(
            [
                [0.12 * width, 0.10 * height],
                [0.88 * width, 0.16 * height],
                [0.82 * width, 0.90 * height],
                [0.15 * width, 0.85 * height],
            ]
        )
        size = ref.texture_size(corners, 4 / 3)
        small = (max(1, size[0] // 4), max(1, size[1] // 4))
        yield name, "default size", image, corners, size, False
        yield name, "1/4 size, stripes", stripes(width, height), corners, small, True


def reprojector_timing(ocl, pattern, corners, tex_size, interp, repeats: int):
    """Best seconds of (reference, kernel, texel-footprint kernel) and their outputs, the three
    interleaved round by round so that the load of a shared machine hits all alike; at least
    ``repeats`` rounds and until each side ran :data:`REPROJECT_MIN_SECONDS`."""
    from difftex.plugins.reproject import warp as ref
    from difftex.plugins.reproject import warp_opencl as rp

    sides = {
        "reference": lambda: ref.reproject(pattern, corners, tex_size, interp),
        "kernel": lambda: rp.reproject_opencl(ocl, pattern, corners, tex_size, interp)[0],
        "texel": lambda: rp.reproject_opencl(
            ocl, pattern, corners, tex_size, interp, footprint="texel"
        )[0],
    }
    best = dict.fromkeys(sides, float("inf"))
    spent = dict.fromkeys(sides, 0.0)
    outputs = {}
    rounds = 0
    while rounds < repeats or (
        min(spent.values()) < REPROJECT_MIN_SECONDS and rounds < REPROJECT_MAX_ROUNDS
    ):
        for key, fn in sides.items():
            t, outputs[key] = best_of(fn, 1)
            best[key] = min(best[key], t)
            spent[key] += t
        rounds += 1
    return best, outputs, rounds


def reprojector_section(sizes, repeats: int, runs: int = 1) -> None:
    from difftex import opencl
    from difftex.plugins.reproject import warp as ref
    from difftex.plugins.reproject import warp_opencl as rp

    print("\n== reprojector: kernel vs reprojector.warp (cv2 supersampled warp + INTER_AREA) ==")
    ocl = opencl.get_context()
    cases = list(reprojector_cases(sizes))
    for interp in ("linear", "cubic", "lanczos"):  # build + first launches outside the timings
        for _, _, pattern, corners, tex_size, _ in cases:
            rp.reproject_opencl(ocl, pattern, corners, tex_size, interp)
            rp.reproject_opencl(ocl, pattern, corners, tex_size, interp, footprint="texel")
    summary: dict = {}
    for run in range(runs):
        if runs > 1:
            print(f"-- run {run + 1} of {runs}")
        for name, label, pattern, corners, tex_size, striped in cases:
            s = ref.supersample_factor(corners, tex_size)
            print(
                f"{name:>10s} {label}: texture {tex_size[0]}x{tex_size[1]}, reference "
                f"supersample {s}, load average {os.getloadavg()[0]:.2f}"
            )
            for interp in ("linear", "cubic", "lanczos"):
                best, out, rounds = reprojector_timing(
                    ocl, pattern, corners, tex_size, interp, repeats
                )
                t_ref, t_k, t_t = best["reference"], best["kernel"], best["texel"]
                summary.setdefault((name, label, interp), []).append(
                    (t_k / t_ref, os.getloadavg()[0])
                )
                inner_diff = np.abs(out["kernel"] - out["reference"])[1:-1, 1:-1].max(axis=2)
                inner_diff = inner_diff * 255
                line = (
                    f"{'':>12s}{interp:>7s}: reference {t_ref:.3f} s, kernel {t_k:.3f} s "
                    f"(ratio {t_k / t_ref:.2f}, max diff {float(inner_diff.max()):.3f} "
                    f"levels, {100 * float((inner_diff < 1).mean()):.3f} % within 1), "
                    f"texel footprint {t_t:.3f} s (ratio {t_t / t_ref:.2f}), "
                    f"best of {rounds}"
                )
                if striped:

                    def rms(x):
                        return float(np.sqrt(np.mean((x[2:-2, 2:-2] - 0.5) ** 2)) * 255)

                    plain = ref.reproject(pattern, corners, tex_size, interp, max_supersample=1)
                    line += (
                        f"; aliasing RMS levels: no filter {rms(plain):.1f}, reference "
                        f"{rms(out['reference']):.1f}, kernel {rms(out['kernel']):.1f}, "
                        f"texel {rms(out['texel']):.1f}"
                    )
                print(line)
    if runs > 1:
        print("kernel / reference time ratio per run (load average after each):")
        for (name, label, interp), values in summary.items():
            figures = "  ".join(f"{r:.2f} ({load:.1f})" for r, load in values)
            print(
                f"  {name:>10s} {label:18s} {interp:>7s}: {figures}   "
                f"worst {max(r for r, _ in values):.2f}"
            )
    print(f"(device: {ocl.description})")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1280x960 only, 2 repeats")
    parser.add_argument("--only", choices=["build", "compositor", "reprojector"])
    parser.add_argument(
        "--runs",
        type=int,
        default=1,
        help="repeat the reprojector section this often and sum up the ratios",
    )
    parser.add_argument(
        "--worker", nargs=4, metavar=("SIDE", "SIZE", "FRAMES", "REPEATS"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.worker:
        side, size, frames, repeats = args.worker
        print(
            json.dumps(
                compositor_worker(
                    argparse.Namespace(
                        side=side, size=size, frames=int(frames), repeats=int(repeats)
                    )
                )
            )
        )
        return
    sizes = ["1280x960"] if args.quick else list(SIZES)
    repeats = 2 if args.quick else 5
    print(f"opencv {cv2.__version__}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    if args.only in (None, "build"):
        build_section()
    if args.only in (None, "compositor"):
        compositor_section(sizes, repeats)
    if args.only in (None, "reprojector"):
        reprojector_section(sizes, repeats, max(args.runs, 1))


if __name__ == "__main__":
    main()
