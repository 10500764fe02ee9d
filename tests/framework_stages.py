"""Small stages used only by the framework tests (no OpenCV features, no Mitsuba)."""

from __future__ import annotations

import numpy as np

from difftex.artifacts import Image, Mask, Selection
from difftex.capture import Capture
from difftex.params import Param
from difftex.stage import Stage

CALLS: dict[str, int] = {}


def _count(name: str) -> None:
    CALLS[name] = CALLS.get(name, 0) + 1


class PickFrames(Stage):
    name = "test.pick"
    summary = "the first `count` usable frames"
    inputs = {"capture": Capture}
    outputs = {"selection": Selection}
    params = (Param("count", "int", 10, "frames to pick", minimum=1),)

    def run(self, ctx, capture):
        _count(self.name)
        chosen = capture.usable[: ctx.params["count"]]
        ctx.record["picked"] = chosen
        return {"selection": Selection(chosen)}


class MeanImage(Stage):
    name = "test.mean"
    summary = "mean of the selected frames"
    inputs = {"capture": Capture, "selection": Selection}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}
    params = (Param("gain", "float", 1.0, "multiply the mean", minimum=0.0),)

    def run(self, ctx, capture, selection):
        _count(self.name)
        frames = [capture.load(i) for i in ctx.progress(selection.indices, desc="mean")]
        ctx.debug("first", frames[0])
        return {
            "diffuse": Image(
                np.mean(frames, axis=0) * ctx.params["gain"],
                info={"frames_used": list(selection.indices)},
            )
        }


class MinImage(Stage):
    name = "test.min"
    summary = "minimum of the selected frames"
    inputs = {"capture": Capture, "selection": Selection}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}

    def run(self, ctx, capture, selection):
        _count(self.name)
        return {"diffuse": Image(np.min([capture.load(i) for i in selection.indices], axis=0))}


class NoiseImage(Stage):
    name = "test.noise"
    summary = "noise from the stage RNG"
    inputs = {"diffuse": Image}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}
    params = (Param("sigma", "float", 0.01, "noise level"),)

    def run(self, ctx, diffuse):
        _count(self.name)
        noise = ctx.rng.normal(0, ctx.params["sigma"], diffuse.pixels.shape).astype(np.float32)
        return {"diffuse": Image(np.clip(diffuse.pixels + noise, 0, 1))}


class Threshold(Stage):
    name = "test.threshold"
    summary = "mask of bright pixels"
    inputs = {"diffuse": Image}
    outputs = {"mask": Mask}
    params = (
        Param("level", "float", 0.5, "threshold", minimum=0.0, maximum=1.0),
        Param("mode", "str", "above", "which side", choices=("above", "below")),
    )

    def run(self, ctx, diffuse):
        _count(self.name)
        grey = diffuse.pixels.mean(axis=2)
        mask = (
            grey > ctx.params["level"]
            if ctx.params["mode"] == "above"
            else grey < ctx.params["level"]
        )
        ctx.record["fraction"] = float(mask.mean())
        return {"mask": Mask(mask)}


class Broken(Stage):
    name = "test.broken"
    summary = "returns the wrong thing"
    inputs = {"capture": Capture}
    outputs = {"selection": Selection}

    def run(self, ctx, capture):
        return {"selection": "oops"}


ALL = (PickFrames, MeanImage, MinImage, NoiseImage, Threshold, Broken)
