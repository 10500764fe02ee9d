"""Speed and peak memory of difftex's pipelines against the straightforward OpenCV script.

Not a test: it prints figures (issue 15's table). For each capture (simulated once and cached:
40 frames of 960x720 PNG and 30 frames of 2592x1944 JPEG q92, the studio scene's glazed tiles)
it runs, each in its own subprocess so that wall time and peak RSS are per process:

- **decode floor**: every frame decoded (``cv2.imread``) on a 2-thread pool, nothing else;
- **naive**: the script a user would write: full-resolution SIFT on every frame, brute-force
  kNN matching with the ratio test, RANSAC, ``cv2.warpPerspective`` to the reference,
  full-resolution NCC, a numpy minimum, then difftex's numpy reference stages for segmentation,
  fitting and reprojection;
- **default** and **best**: ``difftex run pipelines/<name>.yaml --no-cache --no-debug``,

and prints per row the median wall seconds over ``--repeat`` runs, the ratio to the naive
script and to the decode floor (both measured in the same run: the machine is shared and noisy,
so only ratios compare between runs), the peak RSS, the slowest stages and ``texture_mse``.
Peak RSS is the child's own ``ru_maxrss`` (``os.wait4``).

    python benchmarks/bench_pipeline.py                       # both captures, every row
    python benchmarks/bench_pipeline.py --quick               # 640x480, 12 frames (smoke run)
    python benchmarks/bench_pipeline.py --only 960x720x40 --rows floor,naive,default --repeat 3
    python benchmarks/bench_pipeline.py --only 2592x1944x60 --rows floor,default  # memory growth
    python benchmarks/bench_pipeline.py --tree /tmp/old --rows floor,default@old,default  # A/B
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the issue's captures: scene overrides (frames besides the reference); 5 MP at 4 spp, which
#: renders in minutes rather than half an hour and changes no timing
CAPTURES = {
    "960x720x40": {"camera.width": 960, "camera.height": 720, "trajectory.frames": 39},
    "2592x1944x30": {
        "camera.width": 2592,
        "camera.height": 1944,
        "trajectory.frames": 29,
        "camera.jpeg_quality": 92,
        "render.spp": 4,
    },
    "2592x1944x60": {
        "camera.width": 2592,
        "camera.height": 1944,
        "trajectory.frames": 59,
        "camera.jpeg_quality": 92,
        "render.spp": 4,
    },
    "640x480x12": {"camera.width": 640, "camera.height": 480, "trajectory.frames": 11},
}
DEFAULT_CAPTURES = ["960x720x40", "2592x1944x30"]
ROWS = ("floor", "naive", "default", "best")
DECODE_THREADS = 2


def make_capture(values: dict) -> Path:
    """The cached capture, rendered in a subprocess: Linux starts a forked child's ru_maxrss at
    its parent's RSS, so a parent that rendered in-process would inflate every row's peak."""
    code = (
        "import json, sys; from difftex.simulator.testing import make_capture as m; "
        "print(m(None, 'studio', sets=json.loads(sys.argv[1]), cache=True))"
    )
    sets = {"render.spp": 16, "render.supersample": 1, **values}
    out = subprocess.run(
        [sys.executable, "-c", code, json.dumps(sets)],
        check=True,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    ).stdout
    return Path(out.strip().splitlines()[-1])


# --- the rows, each run as `bench_pipeline.py --child ROW CAPTURE OUT` -----------------------


def child_floor(capture_dir: Path, out: Path) -> dict:
    """Decode every frame on a 2-thread pool (OpenCV releases the GIL): the least any
    pipeline that reads the frames can take."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    # the frame files as listed, without parsing capture.yaml and the truth (not decoding)
    paths = sorted(
        str(p)
        for p in (capture_dir / "frames").iterdir()
        if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff")
    )
    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        pixels = sum(
            im.shape[0] * im.shape[1]
            for im in pool.map(lambda p: cv2.imread(p, cv2.IMREAD_UNCHANGED), paths)
        )
    return {"frames": len(paths), "pixels": pixels}


def child_naive(capture_dir: Path, out: Path) -> dict:
    """The naive script; its texture_mse against the truth."""
    import numpy as np

    from difftex import metrics
    from difftex.capture import open_capture

    seconds, texture = baseline(capture_dir)
    truth = open_capture(capture_dir).truth.load("diffuse_texture")
    return {
        "stages": seconds,
        "metrics": {"texture_mse": metrics.texture_mse(texture.astype(np.float32), truth)},
    }


def baseline(capture_dir: Path):
    """The naive script. Returns seconds per stage and the texture."""
    import cv2
    import numpy as np

    from difftex.artifacts import Image
    from difftex.capture import open_capture
    from difftex.plugins.fit.stage import AnnealingFitter
    from difftex.plugins.reproject.warp import WarpReprojector
    from difftex.plugins.segment.floodfill import FloodfillSegmenter
    from difftex.stage import StageContext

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
        good = [
            m
            for m, n in (p for p in bf.knnMatch(des, des_ref, k=2) if len(p) == 2)
            if m.distance < 0.75 * n.distance
        ]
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
    kept = [cap.reference] + ranked[: max(3, round(0.2 * len(ncc)))]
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
    mask = FloodfillSegmenter().run(
        ctx("segment", FloodfillSegmenter), capture=cap, diffuse=diffuse
    )["mask"]
    t["segment"] = time.perf_counter() - start
    start = time.perf_counter()
    quad = AnnealingFitter().run(
        ctx("fit", AnnealingFitter), capture=cap, diffuse=diffuse, mask=mask
    )["quad"]
    t["fit"] = time.perf_counter() - start
    start = time.perf_counter()
    texture = WarpReprojector().run(
        ctx("reproject", WarpReprojector), capture=cap, diffuse=diffuse, quad=quad
    )["texture"]
    t["reproject"] = time.perf_counter() - start
    return t, np.clip(np.rint(texture.pixels * 255), 0, 255) / 255.0


CHILDREN = {"floor": child_floor, "naive": child_naive}


def child_main(row: str, capture_dir: str, out: str) -> None:
    result = CHILDREN[row](Path(capture_dir), Path(out))
    Path(out).write_text(json.dumps(result))


# --- the parent: one subprocess per row and repeat --------------------------------------------

#: ``--tree DIR``: the source tree the ``ROW@old`` rows import difftex from (before/after in one
#: run; a copy of the repository with ``difftex/plugins`` and ``difftex/simulator`` symlinked)
OLD_TREE: Path | None = None


def tree_of(row: str) -> Path:
    """The source tree a row runs: ``--tree`` for ``ROW@old`` rows, else this one. The row's
    process starts there, with that tree's pipelines: ``python -m`` puts the working
    directory first on sys.path, ahead of PYTHONPATH, so a child started in this tree would
    import this tree's difftex whatever PYTHONPATH says."""
    return OLD_TREE if row.endswith("@old") and OLD_TREE is not None else ROOT


def command(row: str, capture_dir: Path, out: Path) -> list[str]:
    if row in CHILDREN:
        return [sys.executable, __file__, "--child", row, str(capture_dir), str(out)]
    pipe = row.partition("@")[0]
    return [
        sys.executable,
        "-m",
        "difftex",
        "run",
        str(tree_of(row) / "pipelines" / f"{pipe}.yaml"),
        "--capture",
        str(capture_dir),
        "--out",
        str(out),
        "--no-cache",
        "--no-debug",
        "-q",
    ]


def run_row(row: str, capture_dir: Path, tmp: Path) -> dict:
    """One subprocess: wall seconds, its own peak RSS (MB), and what it reported."""
    out = tmp / f"{row}-{time.monotonic_ns()}"
    if row in CHILDREN:
        out = out.with_suffix(".json")
    start = time.perf_counter()
    env = dict(os.environ)
    if row.endswith("@old"):
        env["PYTHONPATH"] = str(OLD_TREE)
    proc = subprocess.Popen(command(row, capture_dir, out), cwd=tree_of(row), env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        return {"wall": wall, "rss_mb": usage.ru_maxrss / 1024, "failed": proc.returncode}
    if row in CHILDREN:
        info = json.loads(out.read_text())
    else:
        report = json.loads((out / "report.json").read_text())
        info = {
            "stages": {s["id"]: s["seconds"] for s in report["stages"]},
            "metrics": report.get("metrics", {}),
            "kept": len(report.get("frames", {}).get("used", [])),
        }
    return {"wall": wall, "rss_mb": usage.ru_maxrss / 1024, **info}


def summarise(runs: list[dict]) -> dict:
    """Median wall and peak RSS over the repeats, stages of the median run."""
    ok = [r for r in runs if "failed" not in r]
    if not ok:
        return runs[0]
    ok.sort(key=lambda r: r["wall"])
    mid = ok[(len(ok) - 1) // 2]
    return {
        **mid,
        "wall": statistics.median(r["wall"] for r in ok),
        "rss_mb": statistics.median(r["rss_mb"] for r in ok),
        "walls": [round(r["wall"], 2) for r in runs],
    }


def measure(name: str, rows: list[str], repeat: int) -> dict:
    print(f"\n== {name}: rendering/caching the capture ...", flush=True)
    capture_dir = make_capture(CAPTURES[name])
    frames = sorted((capture_dir / "frames").iterdir())  # not open_capture: keep the parent small
    print(f"   {len(frames)} frames ({frames[0].suffix[1:]}) at {capture_dir}", flush=True)
    runs: dict[str, list[dict]] = {row: [] for row in rows}
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        for _ in range(repeat):  # interleaved, so a busy spell hits every row alike
            for row in rows:
                runs[row].append(run_row(row, capture_dir, Path(tmp)))
    results = {row: summarise(r) for row, r in runs.items()}
    print_table(results)
    return results


def print_table(results: dict) -> None:
    naive = results.get("naive", {}).get("wall")
    floor = results.get("floor", {}).get("wall")
    print(
        f"   {'row':<11} {'wall s':>7} {'/naive':>7} {'/floor':>7} {'peak MB':>8} "
        f"{'texture_mse':>11}  slowest stages (s)   [walls]"
    )
    for row, r in results.items():
        if "failed" in r:
            print(f"   {row:<11} failed (exit {r['failed']})")
            continue

        def ratio(base, wall=r["wall"]):
            return f"{wall / base:6.2f}x" if base else "      -"

        mse = r.get("metrics", {}).get("texture_mse")
        mse_text = f"{mse:11.2f}" if mse is not None else f"{'-':>11}"
        stages = sorted(r.get("stages", {}).items(), key=lambda kv: -kv[1])[:3]
        stage_text = ", ".join(f"{k} {v:.2f}" for k, v in stages)
        print(
            f"   {row:<11} {r['wall']:7.2f} {ratio(naive)} {ratio(floor)} "
            f"{r['rss_mb']:8.0f} {mse_text}  {stage_text}   {r.get('walls')}",
            flush=True,
        )


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        child_main(*sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small capture only")
    parser.add_argument(
        "--only",
        choices=sorted(CAPTURES),
        action="append",
        help="measure only this capture (repeatable)",
    )
    parser.add_argument(
        "--rows",
        default=",".join(ROWS),
        help=f"comma-separated rows to run (default {','.join(ROWS)})",
    )
    parser.add_argument(
        "--repeat", type=int, default=1, help="run each row this many times and report the median"
    )
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument(
        "--tree", type=Path, help="source tree for the default@old / best@old rows (before/after)"
    )
    args = parser.parse_args()
    rows = [r for r in args.rows.split(",") if r]
    unknown = sorted({r.removesuffix("@old") for r in rows} - set(ROWS))
    global OLD_TREE
    OLD_TREE = args.tree
    if any(r.endswith("@old") for r in rows) and OLD_TREE is None:
        parser.error("ROW@old rows need --tree DIR")
    if unknown:
        parser.error(f"unknown rows {unknown} (choose from {', '.join(ROWS)})")
    names = args.only or (["640x480x12"] if args.quick else DEFAULT_CAPTURES)
    # Build the OpenCL programs once (their first build is cached on disk, not timed here).
    warm = [
        sys.executable,
        "-m",
        "difftex",
        "run",
        str(ROOT / "pipelines" / "default.yaml"),
        "--capture",
        str(make_capture(CAPTURES["640x480x12"])),
        "--no-cache",
        "--no-debug",
        "-q",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        subprocess.run(warm + ["--out", str(Path(tmp) / "warm")], check=False, cwd=ROOT)
        print(f"warm-up run (builds the OpenCL programs): {time.perf_counter() - start:.1f} s")
    figures = {name: measure(name, rows, max(1, args.repeat)) for name in names}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
