"""Two small stages for the run-warning and report.html tests (tests/test_run_warnings.py,
tests/test_report_html.py): ``warn.pick`` takes the first ``count`` frames, ``warn.mean``
averages them into the diffuse image and texture and warns with a picture."""

from __future__ import annotations

import numpy as np

from difftex.artifacts import Image, Selection
from difftex.capture import Capture
from difftex.params import Param
from difftex.stage import Stage


class Pick(Stage):
    name = "warn.pick"
    summary = "the first `count` usable frames"
    inputs = {"capture": Capture}
    outputs = {"picked": Selection}
    params = (Param("count", "int", 4, "frames", minimum=1),)

    def run(self, ctx, capture):
        return {"picked": Selection(capture.usable[: ctx.params["count"]])}


class Mean(Stage):
    name = "warn.mean"
    summary = "mean of the picked frames; warns with a picture"
    inputs = {"capture": Capture, "picked": Selection}
    outputs = {"albedo": Image, "sheet": Image}
    products = {"albedo": "diffuse.png", "sheet": "texture.png"}

    def run(self, ctx, capture, picked):
        mean = np.mean([capture.load(i) for i in picked.indices], axis=0).astype(np.float32)
        ctx.warn(
            "the mean is not a minimum",
            code="not_minimum",
            picture=("why", np.zeros((4, 4, 3), np.float32)),
        )
        return {
            "albedo": Image(mean, info={"frames_used": list(picked.indices)}),
            "sheet": Image(mean[:8, :12].copy()),
        }


PIPE = """\
difftex_pipeline: 1
stages:
  - id: pick
    use: warn.pick
  - id: mean
    use: warn.mean
"""
