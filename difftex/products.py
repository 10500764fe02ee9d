"""What a run makes of its stages' outputs: the run files (docs/DESIGN.md section 3) and the
inputs of the metrics (section 4).

A stage declares which of its outputs become a run product (``Stage.products``: output slot ->
product name), so the runner needs no slot name: it keeps the last artifact declared for each
product, writes the pictures and hands the metrics what they compare.

Besides the pictures, the texture product becomes the files a texture artist takes away
(:func:`run_files`): ``texture.exr`` (the texture as written, in linear light), ``material.gltf``
(a glTF 2.0 quad showing texture.png) and, when a previewer is given, ``preview.png`` (the
material rendered by an installed previewer: the ``difftex.previewers`` entry point group, which
the simulator fills; the framework never renders itself). An ``Image`` product with no pixels
(:func:`not_produced`) is a product its stage was not asked for: no file.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from .artifacts import Artifact, Image, Quad
from .errors import DifftexError
from .gltf import encode_gltf, quad_gltf, quad_size
from .imageio import encode_exr, encode_image, from_float
from .transfer import capture_transfer, to_linear

log = logging.getLogger("difftex")

#: entry point group of the previewers (``name = "module:function"``, see :func:`load_previewer`)
PREVIEWERS_GROUP = "difftex.previewers"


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
TILEABLE = "texture_tileable.png"
ROUGHNESS = "roughness.png"
#: files made from the texture product, not declared by any stage
TEXTURE_EXR = "texture.exr"
MATERIAL = "material.gltf"
PREVIEW = "preview.png"

PRODUCTS: dict[str, Product] = {
    DIFFUSE: Product(Image, DIFFUSE, metric="diffuse"),
    TEXTURE: Product(Image, TEXTURE, metric="texture"),
    CONFIDENCE: Product(Image, CONFIDENCE, frames_encoding=False),
    CORNERS: Product(Quad, metric="corners"),
    TILEABLE: Product(Image, TILEABLE),
    ROUGHNESS: Product(Image, ROUGHNESS, frames_encoding=False),
}


def not_produced() -> Image:
    """The value of an optional product's slot when its stage was not asked for it (e.g. the
    tileable texture with ``tileable: false``): an empty Image, which writes no file."""
    return Image(np.zeros((0, 0, 3), np.float32), info={"produced": False})


def _produced(artifact) -> bool:
    return isinstance(artifact, Image) and artifact.pixels.size > 0


def encode_for(capture, pixels: np.ndarray) -> np.ndarray:
    """Same encoding as the frames: 8-bit stays 8-bit, 16-bit and float become 16-bit PNG."""
    dtype = np.uint8 if capture.bit_depth == 8 else np.uint16
    return from_float(pixels, dtype, clip_unit=True)


def _roundtrip(capture, pixels: np.ndarray) -> np.ndarray:
    encoded = encode_for(capture, pixels)
    scale = 255.0 if encoded.dtype == np.uint8 else 65535.0
    return encoded.astype(np.float32) / np.float32(scale)


def pictures(capture, chosen: dict[str, Artifact]) -> dict[str, np.ndarray]:
    """Run file name -> encoded picture, for each product with a file that was produced."""
    out = {}
    for name, product in PRODUCTS.items():
        artifact = chosen.get(name)
        if product.file is None or not _produced(artifact):
            continue
        out[product.file] = (
            encode_for(capture, artifact.pixels)
            if product.frames_encoding
            else from_float(artifact.pixels, np.uint8)
        )
    return out


def linear_texture(capture, texture: Image) -> np.ndarray:
    """The texture as texture.png holds it (quantised like the frames), in linear light: what
    texture.exr stores, so the EXR is exactly the PNG decoded with the capture's transfer
    function (:func:`difftex.transfer.capture_transfer`)."""
    return to_linear(
        _roundtrip(capture, texture.pixels), capture_transfer(capture.metadata, capture.bit_depth)
    )


def physical_size(capture) -> list | None:
    """The sample's (width, height) in metres when the capture says (ground truth's
    ``material_size_m``, or ``metadata.material_size_m``), else None."""
    for source in (getattr(capture.truth, "raw", None), capture.metadata):
        if isinstance(source, dict) and source.get("material_size_m") is not None:
            return source["material_size_m"]
    return None


def load_previewer() -> Callable:
    """The installed previewer (the first of the ``difftex.previewers`` entry points by name):
    ``render(linear_bgr, size_m) -> BGR picture``. A :class:`DifftexError` (exit 2) when none
    is installed or it fails to load, so a ``--preview`` run is refused before it starts."""
    entries = sorted(
        importlib_metadata.entry_points(group=PREVIEWERS_GROUP), key=lambda ep: ep.name
    )
    if not entries:
        raise DifftexError(
            f"no previewer is installed (entry point group {PREVIEWERS_GROUP})",
            "--preview",
            fix="install difftex with its simulator, or run without --preview",
        )
    try:
        return entries[0].load()
    except Exception as exc:
        raise DifftexError(
            f"the previewer {entries[0].name!r} cannot be loaded ({exc})",
            "--preview",
            fix="reinstall difftex, or run without --preview",
        ) from None


def run_files(
    capture, chosen: dict[str, Artifact], previewer: Callable | None = None
) -> dict[str, bytes]:
    """Run file name -> bytes: the :func:`pictures` as PNG and, from the texture product,
    texture.exr, material.gltf and (with ``previewer``) preview.png. Deterministic."""
    files = {
        name: encode_image(picture, Path(name).suffix)
        for name, picture in pictures(capture, chosen).items()
    }
    texture = chosen.get(TEXTURE)
    if not _produced(texture):
        return files
    linear = linear_texture(capture, texture)
    files[TEXTURE_EXR] = encode_exr(linear)
    height, width = texture.pixels.shape[:2]
    aspect = float(texture.info.get("aspect", width / height))  # the material's, if pixels differ
    size_m = quad_size(physical_size(capture), aspect)
    roughness = chosen.get(ROUGHNESS)
    factor = roughness.info.get("roughness_factor", 1.0) if _produced(roughness) else 1.0
    if not (isinstance(factor, (int, float)) and math.isfinite(factor)):
        factor = 1.0
    files[MATERIAL] = encode_gltf(quad_gltf(TEXTURE, size_m, roughness=float(factor)))
    if previewer is not None:
        picture = np.asarray(previewer(linear, size_m))
        if picture.dtype != np.uint8:
            picture = from_float(np.clip(picture, 0.0, 1.0), np.uint8)
        files[PREVIEW] = encode_image(picture, ".png")
    return files


def metric_inputs(capture, chosen: dict[str, Artifact]) -> dict[str, np.ndarray | None]:
    """Keyword arguments of :func:`difftex.metrics.compute_metrics` from the products: the
    pictures as written (the integers the files hold), the quad's corners unrounded."""
    inputs: dict[str, np.ndarray | None] = {}
    for name, product in PRODUCTS.items():
        if product.metric is None:
            continue
        artifact = chosen.get(name)
        if _produced(artifact):
            inputs[product.metric] = encode_for(capture, artifact.pixels)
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
    if name == TEXTURE and _produced(artifact):
        return {"texture_size": [int(artifact.pixels.shape[1]), int(artifact.pixels.shape[0])]}
    if name == CORNERS and isinstance(artifact, Quad):
        return {"corners": np.asarray(artifact.corners, dtype=float).round(4).tolist()}
    return {}
