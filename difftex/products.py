"""What a run makes of its stages' outputs: the run files (docs/DESIGN.md section 3) and the
inputs of the metrics (section 4).

A stage declares which of its outputs become a run product (``Stage.products``: output slot ->
product name), so the runner needs no slot name: it keeps the last artifact declared for each
product, writes the pictures and hands the metrics what they compare.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .artifacts import Artifact, Image, Quad
from .imageio import from_float


@dataclass(frozen=True)
class Product:
    """One run product.

    ``file``: the picture it is written to in OUT (None: none); ``frames_encoding``: written
    like the frames (8-bit stays 8-bit, else 16-bit) rather than as 8-bit; ``metric``: the
    keyword of :func:`difftex.metrics.compute_metrics` it feeds (None: none)."""

    artifact: type[Artifact]
    file: str | None = None
    frames_encoding: bool = True
    metric: str | None = None


DIFFUSE = "diffuse.png"
TEXTURE = "texture.png"
CONFIDENCE = "confidence.png"
CORNERS = "corners"

PRODUCTS: dict[str, Product] = {
    DIFFUSE: Product(Image, DIFFUSE, metric="diffuse"),
    TEXTURE: Product(Image, TEXTURE, metric="texture"),
    CONFIDENCE: Product(Image, CONFIDENCE, frames_encoding=False),
    CORNERS: Product(Quad, metric="corners"),
}


def encode_for(capture, pixels: np.ndarray) -> np.ndarray:
    """Same encoding as the frames: 8-bit stays 8-bit, 16-bit and float become 16-bit PNG."""
    dtype = np.uint8 if capture.bit_depth == 8 else np.uint16
    return from_float(np.clip(pixels, 0.0, 1.0), dtype)


def _roundtrip(capture, pixels: np.ndarray) -> np.ndarray:
    encoded = encode_for(capture, pixels)
    scale = 255.0 if encoded.dtype == np.uint8 else 65535.0
    return encoded.astype(np.float32) / np.float32(scale)


def pictures(capture, chosen: dict[str, Artifact]) -> dict[str, np.ndarray]:
    """Run file name -> encoded picture, for each product with a file that was produced."""
    out = {}
    for name, product in PRODUCTS.items():
        artifact = chosen.get(name)
        if product.file is None or not isinstance(artifact, Image):
            continue
        out[product.file] = encode_for(capture, artifact.pixels) if product.frames_encoding \
            else from_float(artifact.pixels, np.uint8)
    return out


def metric_inputs(capture, chosen: dict[str, Artifact]) -> dict[str, np.ndarray | None]:
    """Keyword arguments of :func:`difftex.metrics.compute_metrics` from the products: the
    pictures as written (quantised like the frames), the quad's corners unrounded."""
    inputs: dict[str, np.ndarray | None] = {}
    for name, product in PRODUCTS.items():
        if product.metric is None:
            continue
        artifact = chosen.get(name)
        if isinstance(artifact, Image):
            inputs[product.metric] = _roundtrip(capture, artifact.pixels)
        elif isinstance(artifact, Quad):
            inputs[product.metric] = np.asarray(artifact.corners)
        else:
            inputs[product.metric] = None
    return inputs


def fragment(name: str, artifact: Artifact) -> dict:
    """The report fragment a product contributes by being one (report.json keys)."""
    if name == DIFFUSE and isinstance(artifact, Image) and "frames_used" in artifact.info:
        # what the compositor really used
        return {"frames": {"used": [int(i) for i in artifact.info["frames_used"]]}}
    if name == TEXTURE and isinstance(artifact, Image):
        return {"texture_size": [int(artifact.pixels.shape[1]), int(artifact.pixels.shape[0])]}
    if name == CORNERS and isinstance(artifact, Quad):
        return {"corners": np.asarray(artifact.corners, dtype=float).round(4).tolist()}
    return {}
