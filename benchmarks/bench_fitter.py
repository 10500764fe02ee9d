"""Benchmark the rectangle fitters (not a test): accuracy, refinement gain, OpenCL speed-up.

    python benchmarks/bench_fitter.py              # 640x480, 1280x960, 4032x3024 views, 3 repeats
    python benchmarks/bench_fitter.py --quick      # 640x480 only, 1 repeat
    python benchmarks/bench_fitter.py --json out.json

Views are synthetic (tests/test_fitter.py's ``make_view``): a 20 x 15 cm rectangle seen from
50 cm, fronto-parallel and tilted, one with a notch cut into an edge, one with a 2-degree error in
the IMU orientation. For each it prints (errors against the largest rectangle inside the mask:
the true rectangle, or for the notched view the rectangle with the notch trimmed off)

- the corner error (mean / max px, best cyclic shift) of ``fitter.annealing`` with and without
  the sub-pixel refinement (the refinement's gain), and of ``fitter.annealing_opencl``;
- the projected area found and the corner distance between the reference and OpenCL results;
- timings, the best of the repeats, interleaved: the reference stage (numpy), the OpenCL stage
  with its default population, with ``population: 1`` (the reference's 7 x 200 search on the
  device), and with 32 chains per restart; the annealing step alone (the chains), the polish,
  and the whole stage (starts and refinement included), and the whole stage's speed-up.

Figures are for this machine and its OpenCL device (printed first); on a CPU device chains run
only as far as there are cores, on a GPU all chains of a population run side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_fitter import corner_distances, make_view, perturbed, write_view_capture  # noqa: E402

from difftex import opencl  # noqa: E402
from difftex.artifacts import Image, Mask  # noqa: E402
from difftex.plugins.fit.annealing_opencl import AnnealingOpenclFitter  # noqa: E402
from difftex.plugins.fit.rectangle import quad_area  # noqa: E402
from difftex.plugins.fit.stage import AnnealingFitter  # noqa: E402
from difftex.stage import StageContext  # noqa: E402


def timed(cls):
    """``cls`` with its annealing and polish timed into ``ctx.record['timing']``."""

    class Timed(cls):
        def anneal(self, ctx, problem, starts):
            t0 = time.perf_counter()
            out = super().anneal(ctx, problem, starts)
            ctx.record.setdefault("timing", {})["anneal_s"] = time.perf_counter() - t0
            return out

        def polish(self, ctx, problem, state):
            t0 = time.perf_counter()
            out = super().polish(ctx, problem, state)
            ctx.record.setdefault("timing", {})["polish_s"] = time.perf_counter() - t0
            return out

    Timed.__name__ = cls.__name__
    return Timed


def run(cls, capture, view, **params):
    ctx = StageContext("fit", cls.defaults() | params, seed=0)
    t0 = time.perf_counter()
    quad = cls().run(ctx, capture=capture, diffuse=Image(view.image), mask=Mask(view.mask))["quad"]
    ctx.record["timing"]["total_s"] = time.perf_counter() - t0
    return quad, ctx.record


def cases(quick: bool):
    small = dict(size=(640, 480), f=600.0)
    big = dict(size=(1280, 960), f=1200.0)
    out = [
        ("640 tilted 40", dict(tilt=40, yaw=25, angle=-0.2, **small), None),
        ("640 fronto", dict(tilt=0, angle=0.3, **small), None),
        ("640 notched", dict(tilt=30, angle=0.1, notch=(-0.02, 0.01, 0.02), **small), None),
        ("640 imu 2deg off", dict(tilt=40, yaw=10, angle=0.2, **small), 2.0),
    ]
    if not quick:
        huge = dict(size=(4032, 3024), f=3780.0)
        out += [
            ("1280 tilted 40", dict(tilt=40, yaw=25, angle=-0.2, **big), None),
            ("1280 tilted 55", dict(tilt=55, yaw=-60, angle=0.6, **big), None),
            ("4032 tilted 40", dict(tilt=40, yaw=25, angle=-0.2, **huge), None),
            ("4032 fronto", dict(tilt=0, angle=0.3, **huge), None),
        ]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    ocl = opencl.get_context()
    device = ocl.description if ocl else f"none: {opencl.no_device_reason()}"
    print(f"OpenCL device: {device}")
    Ref, Dev = timed(AnnealingFitter), timed(AnnealingOpenclFitter)
    variants = [
        ("reference", Ref, {}),
        ("reference, no refine", Ref, {"refine": False}),
        ("opencl default", Dev, {}),
        ("opencl pop 1", Dev, {"population": 1}),
        ("opencl pop 32", Dev, {"population": 32}),
    ]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, kw, imu_error) in enumerate(cases(args.quick)):
            view = make_view(**kw)
            orientation = True if imu_error is None else perturbed(view.q, imu_error)
            capture = write_view_capture(Path(tmp) / f"c{i}", view, orientation)
            run(Dev, capture, view, population=1)  # warm-up: program build, JIT
            best: dict[str, dict] = {}
            for _ in range(repeats):
                for name, cls, params in variants:
                    quad, rec = run(cls, capture, view, **params)
                    d, _ = corner_distances(quad.corners, view.expected)
                    prev = best.get(name)
                    timing = dict(rec["timing"])
                    if prev is not None:
                        timing = {k: min(v, prev["timing"].get(k, v)) for k, v in timing.items()}
                    best[name] = {
                        "corners": quad.corners,
                        "area": rec["area_px"],
                        "err_mean": float(d.mean()),
                        "err_max": float(d.max()),
                        "timing": timing,
                    }
            ref = best["reference"]
            row = {"case": label, "size": list(kw["size"])}
            print(
                f"\n{label}: {kw['size'][0]}x{kw['size'][1]}, largest rectangle inside the mask "
                f"{quad_area(view.expected):.0f} px (corner errors against it)"
            )
            print(
                f"  {'variant':22s} {'err mean':>8s} {'err max':>8s} {'area':>9s} {'d(ref)':>7s}"
                f" {'anneal s':>9s} {'polish s':>9s} {'total s':>8s} {'speedup':>8s}"
            )
            for name, _, _ in variants:
                b = best[name]
                dref, _ = corner_distances(b["corners"], ref["corners"])
                t = b["timing"]
                speed = ref["timing"]["total_s"] / t["total_s"]
                print(
                    f"  {name:22s} {b['err_mean']:8.3f} {b['err_max']:8.3f} {b['area']:9.0f}"
                    f" {dref.max():7.3f} {t['anneal_s']:9.4f} {t.get('polish_s', 0):9.4f}"
                    f" {t['total_s']:8.4f} {speed:7.1f}x"
                )
                row[name] = {k: v for k, v in b.items() if k != "corners"} | {
                    "dist_to_reference_max": float(dref.max()),
                    "speedup_total": speed,
                    "speedup_anneal": ref["timing"]["anneal_s"] / t["anneal_s"],
                }
            results.append(row)
    if args.json:
        args.json.write_text(
            json.dumps(
                {"device": ocl.description if ocl else None, "repeats": repeats, "cases": results},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
