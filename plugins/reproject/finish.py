"""What both reprojectors do to a texture once it is resampled: the options texture artists ask
for (``power_of_two``, ``tileable``), in one place so ``reprojector.warp`` and
``reprojector.opencl`` give the same result.

- ``power_of_two``: each side rounded to the nearest power of two (nearest in ratio: 181 -> 128,
  182 -> 256, the geometric midpoint being 181.02), chosen *before* resampling, so the texture is
  rendered at that size from the photos rather than rescaled. The material's aspect is kept in
  the texture's ``info["aspect"]`` for material.gltf (the quad keeps the sample's shape while
  the picture is stretched to square-ish power-of-two sides, as game engines expect).
- ``tileable``: a second texture (``texture_tileable.png``) whose opposite borders meet: a seam
  cross-fade over a band of ``tile_band`` times each side. Column ``d`` from the left edge and
  column ``d`` from the right edge (``d`` < band) are mixed with the weight ``0.5 (1 - d /
  band)`` of the other, so the two edge columns become their mean (equal: no seam when the
  texture repeats) and the mix fades to nothing at the band's inner edge; then rows likewise.
  Texels outside the bands are unchanged. A cross-fade, not a synthesis: a strong feature near
  one border shows faintly, mirrored, near the other.
"""

from __future__ import annotations

import math

import numpy as np

from difftex import products
from difftex.artifacts import Image
from difftex.params import Param

#: default band of the seam cross-fade, as a fraction of each side
DEFAULT_TILE_BAND = 0.125

PARAMS = (
    Param(
        "power_of_two",
        "bool",
        False,
        "round each texture side to the nearest power of two "
        "(before resampling; material.gltf keeps the sample's aspect)",
    ),
    Param(
        "tileable",
        "bool",
        False,
        "also write texture_tileable.png: opposite borders "
        "cross-faded over tile_band so the texture repeats without a seam",
    ),
    Param(
        "tile_band",
        "float",
        DEFAULT_TILE_BAND,
        "width of the cross-faded border band of the tileable texture, as a fraction of each side",
        minimum=0.01,
        maximum=0.5,
    ),
)


def nearest_power_of_two(n: int, maximum: int | None = None) -> int:
    """The power of two nearest ``n`` in ratio (ties up), at most ``maximum`` when given."""
    p = 1 << max(int(math.floor(math.log2(max(int(n), 1)) + 0.5)), 0)
    if maximum is not None:
        while p > maximum and p > 1:
            p >>= 1
    return p


def finished_size(size, power_of_two: bool, max_side: int) -> tuple[int, int]:
    """The texture size to resample at: ``size`` or its sides' nearest powers of two."""
    if not power_of_two:
        return int(size[0]), int(size[1])
    return (nearest_power_of_two(size[0], max_side), nearest_power_of_two(size[1], max_side))


def _fade_axis(texture: np.ndarray, band: int, axis: int) -> np.ndarray:
    out = np.array(texture, dtype=np.float32, copy=True)
    n = texture.shape[axis]
    band = min(band, n // 2)
    for d in range(band):
        w = np.float32(0.5 * (1.0 - d / band))
        near = np.take(texture, d, axis=axis)
        far = np.take(texture, n - 1 - d, axis=axis)
        index = [slice(None)] * texture.ndim
        index[axis] = d
        out[tuple(index)] = (1 - w) * near + w * far
        index[axis] = n - 1 - d
        out[tuple(index)] = (1 - w) * far + w * near
    return out


def tileable(texture: np.ndarray, band: float = DEFAULT_TILE_BAND) -> np.ndarray:
    """``texture`` (H x W x C float) with its left/right, then top/bottom borders cross-faded
    over ``band`` times each side (at least one texel): its edge columns are equal, its edge
    rows too, and texels outside the bands are unchanged (module doc)."""
    h, w = texture.shape[:2]
    out = _fade_axis(texture, max(int(round(band * w)), 1), axis=1)
    return _fade_axis(out, max(int(round(band * h)), 1), axis=0)


def finish(texture: Image, params: dict, aspect: float) -> dict[str, Image]:
    """The reprojector's outputs from its resampled ``texture``: ``texture`` (with the
    material's ``aspect`` in its info) and ``tileable`` (its tileable variant, or
    :func:`difftex.products.not_produced` when ``tileable`` is off)."""
    texture.info["aspect"] = float(aspect)
    if not params.get("tileable", False):
        return {"texture": texture, "tileable": products.not_produced()}
    band = float(params.get("tile_band", DEFAULT_TILE_BAND))
    tiled = Image(
        tileable(texture.pixels, band),
        valid=texture.valid,
        info={"tile_band": band, "aspect": float(aspect)},
    )
    return {"texture": texture, "tileable": tiled}
