"""Speed of the default pipeline against the straightforward OpenCV script a user would write.

Not a test: it prints figures. For each capture (a simulated 30-frame 1280x960 studio capture and
6 frames of 4032x3024; rendered once and cached), it runs

- **difftex**: ``pipelines/default.yaml`` through the runner, cache off;
- **baseline**: full-resolution SIFT on every frame, brute-force kNN matching with the ratio
  test, RANSAC, ``cv2.warpPerspective`` to the reference, full-resolution NCC, a numpy minimum,
  then difftex's numpy reference stages for segmentation, fitting and reprojection (what the
  user would otherwise write by hand),

in the same process, and prints seconds per stage, the ratio baseline / difftex, and both
``texture_mse`` values against the ground truth.

    python benchmarks/bench_pipeline.py            # both sizes
    python benchmarks/bench_pipeline.py --quick    # 640x480, 12 frames (a smoke run)
    python benchmarks/bench_pipeline.py --only 4032x3024x6 --repeat 2
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

import difftex
from difftex import metrics
from difftex.artifacts import Image
from difftex.capture import open_capture
from difftex.plugins.fit.stage import AnnealingFitter
from difftex.plugins.reproject.warp import WarpReprojector
from difftex.plugins.segment.floodfill import FloodfillSegmenter
from difftex.stage import StageContext

ROOT = Path(__file__).resolve().parents[1]
SIZES = {"1280x960x30": {"camera.width": 1280, "camera.height": 960, "trajectory.frames": 30},
         "4032x3024x6": {"camera.width": 4032, "camera.height": 3024, "trajectory.frames": 5},
         "640x480x12": {"camera.width": 640, "camera.height": 480, "trajectory.frames": 11}}


def make_capture(values: dict) -> Path:
    from difftex.simulator.testing import make_capture as simulate
    return simulate(None, "studio", sets={"render.spp": 16, "render.supersample": 1, **values},
                    cache=True)


def baseline(capture_dir: Path) -> tuple[dict, np.ndarray]:
    """The naive script. Returns seconds per stage and the texture."""
    cap = open_capture(capture_dir)
    t = {}
    start = time.perf_counter()
    ref = cap.load_raw(cap.reference)
    grey_ref = cv2.cvtColor(ref, cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create()
    kp_ref, des_ref = sift.detectAndCompute(grey_ref, None)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    homographies = {cap.reference: np.eye(3)}
    for i in range(len(cap.frames)):
        if i == cap.reference:
            continue
        frame = cap.load_raw(i)
        kp, des = sift.detectAndCompute(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), None)
        if des is None or len(kp) < 8:
            continue
        good = [m for m, n in (p for p in bf.knnMatch(des, des_ref, k=2) if len(p) == 2)
                if m.distance < 0.75 * n.distance]
        if len(good) < 15:
            continue
        src = np.float32([kp[m.queryIdx].pt for m in good])
        dst = np.float32([kp_ref[m.trainIdx].pt for m in good])
        H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        if H is not None:
            homographies[i] = H
    t["align"] = time.perf_counter() - start

    start = time.perf_counter()
    size = (cap.width, cap.height)
    ncc = {}
    ref_f = grey_ref.astype(np.float32)
    for i, H in homographies.items():
        if i == cap.reference:
            continue
        frame = cv2.cvtColor(cap.load_raw(i), cv2.COLOR_BGR2GRAY).astype(np.float32)
        warped = cv2.warpPerspective(frame, H, size)
        valid = cv2.warpPerspective(np.ones_like(frame), H, size) > 0.999
        a, b = warped[valid] - warped[valid].mean(), ref_f[valid] - ref_f[valid].mean()
        ncc[i] = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
    ranked = sorted((i for i in ncc if ncc[i] > 0.75), key=lambda i: -ncc[i])
    kept = [cap.reference] + ranked[:max(3, round(0.2 * len(ncc)))]
    t["score"] = time.perf_counter() - start

    start = time.perf_counter()
    result = ref.astype(np.float32)
    for i in kept[1:]:
        frame = cap.load_raw(i).astype(np.float32)
        warped = cv2.warpPerspective(frame, homographies[i], size, borderValue=(1e9, 1e9, 1e9))
        result = np.minimum(result, warped)
    scale = 255.0 if ref.dtype == np.uint8 else 65535.0
    diffuse = Image(result / scale)
    t["composite"] = time.perf_counter() - start

    ctx = lambda stage_id, cls: StageContext(stage_id, cls.defaults(), 0)  # noqa: E731
    start = time.perf_counter()
    mask = FloodfillSegmenter().run(ctx("segment", FloodfillSegmenter), capture=cap,
                                    diffuse=diffuse)["mask"]
    t["segment"] = time.perf_counter() - start
    start = time.perf_counter()
    quad = AnnealingFitter().run(ctx("fit", AnnealingFitter), capture=cap, diffuse=diffuse,
                                 mask=mask)["quad"]
    t["fit"] = time.perf_counter() - start
    start = time.perf_counter()
    texture = WarpReprojector().run(ctx("reproject", WarpReprojector), capture=cap,
                                    diffuse=diffuse, quad=quad)["texture"]
    t["reproject"] = time.perf_counter() - start
    return t, np.clip(np.rint(texture.pixels * 255), 0, 255) / 255.0


def measure(name: str, values: dict) -> None:
    print(f"\n== {name}: rendering/caching the capture ...", flush=True)
    capture_dir = make_capture(values)
    cap = open_capture(capture_dir)
    truth_texture = cap.truth.load("diffuse_texture")
    print(f"   {len(cap.frames)} frames of {cap.width}x{cap.height} at {capture_dir}")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        report = difftex.run(ROOT / "pipelines" / "default.yaml", capture=capture_dir,
                             out=Path(tmp) / "out", use_cache=False, debug=False)
        ours_total = time.perf_counter() - start
    ours = {s["id"]: s["seconds"] for s in report["stages"]}
    base, base_texture = baseline(capture_dir)
    base_mse = metrics.texture_mse(base_texture.astype(np.float32), truth_texture)
    print(f"   {'stage':<10} {'difftex s':>10} {'baseline s':>11} {'ratio':>7}")
    for stage in ("select", "align", "score", "composite", "segment", "fit", "reproject"):
        a, b = ours.get(stage, 0.0), base.get(stage, 0.0)
        ratio = f"{b / a:6.1f}x" if a > 0 and b > 0 else "      -"
        print(f"   {stage:<10} {a:10.2f} {b:11.2f} {ratio}")
    ours_sum, base_sum = sum(ours.values()), sum(base.values())
    print(f"   {'stages':<10} {ours_sum:10.2f} {base_sum:11.2f} {base_sum / ours_sum:6.1f}x")
    print(f"   (difftex's whole run, with metrics, report and output files: {ours_total:.2f} s)")
    print(f"   frames kept: difftex {len(report['frames']['used'])}")
    print(f"   texture_mse: difftex {report['metrics']['texture_mse']:.2f}  "
          f"baseline {base_mse:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small capture only")
    parser.add_argument("--only", choices=sorted(SIZES), action="append",
                        help="measure only this capture (repeatable)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="measure each capture this many times (timings are noisy)")
    args = parser.parse_args()
    names = args.only or (["640x480x12"] if args.quick else ["1280x960x30", "4032x3024x6"])
    # Build the OpenCL programs once (first-call build time is reported by bench_kernels.py).
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        difftex.run(ROOT / "pipelines" / "default.yaml", capture=make_capture(SIZES["640x480x12"]),
                    out=Path(tmp) / "warm", use_cache=False, debug=False)
        print(f"warm-up run (builds the OpenCL programs): {time.perf_counter() - start:.1f} s")
    for _ in range(max(1, args.repeat)):
        for name in names:
            measure(name, SIZES[name])


if __name__ == "__main__":
    main()
