"""The fuzz sandbox shared by tests/test_fuzz.py (generated cases) and tests/test_corpus.py (the
fixed corpus): a folder holding a tiny capture, pipelines, scenes and suites, with everything
outside OUT watched; the in-process ``difftex`` call; the case counters for the summary line.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import yaml

from difftex.cli import main

REPO = Path(__file__).resolve().parent.parent
#: cases replayed this session, by kind (``corpus:<family>`` for the fixed corpus)
CASES: Counter = Counter()
#: case id -> peak RSS (MB) of the corpus subprocess cases
PEAKS: dict[str, float] = {}
TINY_PIPELINE = """\
difftex_pipeline: 1
name: tiny
seed: 0
stages:
  - id: select
    use: selector.hemisphere
  - id: align
    use: matcher.sift
    with: {working_size: 64}
  - id: score
    use: scorer.ncc
    with: {working_size: 32}
  - id: composite
    use: compositor.min
"""


def write_tiny_capture(root: Path, n: int = 5, size=(96, 72), seed: int = 0) -> Path:
    """Shifted views of one smooth random texture (SIFT aligns them in milliseconds)."""
    rng = np.random.default_rng(seed)
    w, h = size
    texture = cv2.GaussianBlur(rng.random((2 * h, 2 * w, 3)).astype(np.float32), (0, 0), 1.5)
    texture = np.uint8(255 * (texture - texture.min()) / np.ptp(texture))
    (root / "frames").mkdir(parents=True)
    frames = []
    for i in range(n):
        dx, dy = rng.uniform(-3, 3, 2)
        shift = np.array([[1, 0, w / 2 + dx], [0, 1, h / 2 + dy], [0, 0, 1.0]])
        image = cv2.warpPerspective(
            texture, shift, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
        )
        name = f"frames/{i:04d}.png"
        cv2.imwrite(str(root / name), image)
        half = 0.1 * i
        frames.append(
            {
                "image": name,
                "time": 0.5 * i,
                "orientation": [float(np.cos(half)), float(np.sin(half)), 0.0, 0.0],
            }
        )
    doc = {
        "difftex_capture": 1,
        "camera": {
            "width": w,
            "height": h,
            "fx": 80.0,
            "fy": 80.0,
            "cx": w / 2 - 0.5,
            "cy": h / 2 - 0.5,
        },
        "reference": 0,
        "frames": frames,
    }
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


class Sandbox:
    """A folder holding everything a case may touch; everything outside OUT is watched."""

    def __init__(self, root: Path):
        self.root = root
        self.cap = write_tiny_capture(root / "cap")
        self.capture_text = (self.cap / "capture.yaml").read_text()
        (root / "pipelines").mkdir()
        self.pipeline = root / "pipelines" / "tiny.yaml"
        self.pipeline.write_text(TINY_PIPELINE)
        for name in ("default", "numpy", "baseline-median"):
            shutil.copy(REPO / "pipelines" / f"{name}.yaml", root / "pipelines")
        (root / "scenes").mkdir()
        for name in ("studio", "two_materials"):
            shutil.copy(REPO / "scenes" / f"{name}.yaml", root / "scenes")
        (root / "suites").mkdir()
        shutil.copy(REPO / "suites" / "quick.yaml", root / "suites")
        (root / "outside").mkdir()
        (root / "outside" / "victim.txt").write_text("not difftex's\n")
        shutil.copy(self.cap / "frames" / "0001.png", root / "outside" / "secret.png")
        (root / "cwd").mkdir()
        (root / "work").mkdir()  # generated files live here
        self.outs = root / "outs"
        self.outs.mkdir()
        self.cache = root / "cache"
        self._n = 0

    def fresh_out(self) -> Path:
        self._n += 1
        return self.outs / f"out{self._n}"

    def run_argv(self, out: Path, *flags: str) -> list[str]:
        """``difftex run`` of the tiny pipeline on the sandbox capture into ``out``."""
        return ["run", str(self.pipeline), "--capture", str(self.cap), "--out", str(out), *flags]

    def work_file(self, name: str, text: str | bytes) -> Path:
        path = self.root / "work" / name
        if path.is_symlink() or path.exists():
            path.unlink()
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8", errors="surrogatepass")
        return path

    def snapshot(self) -> dict:
        """Every path outside OUTs and the cache, with its size and mtime."""
        seen = {}
        for dirpath, dirnames, filenames in os.walk(self.root):
            here = Path(dirpath)
            if here == self.root:
                dirnames[:] = [d for d in dirnames if d not in ("outs", "cache")]
            for name in dirnames + filenames:
                path = here / name
                st_ = path.lstat()
                seen[str(path.relative_to(self.root))] = (st_.st_size, st_.st_mtime_ns)
        return seen


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(["-q", *argv])
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


def tiny_truth(box: Sandbox) -> dict:
    """A ground truth for the tiny capture (the reference frame as its own diffuse truth)."""
    doc = yaml.safe_load(box.capture_text)
    return {
        "difftex_truth": 1,
        "diffuse_reference": "diffuse_reference.png",
        "diffuse_texture": "diffuse_texture.png",
        "albedo_encoding": "srgb",
        "material_size_m": [0.2, 0.15],
        "material_corners": [[20.0, 15.0], [75.0, 15.0], [75.0, 55.0], [20.0, 55.0]],
        "frames": [
            {"homography": np.eye(3).tolist(), "orientation_true": f["orientation"]}
            for f in doc["frames"]
        ],
    }
