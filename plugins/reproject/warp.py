"""Reprojecting the fitted rectangle to a rectangular texture (``reprojector.warp``).

Corner convention (the same as the simulator's ``material_corners`` and DESIGN.md): a texture of
``W x H`` pixels has its corner (0, 0) at the *outer* top-left corner of its pixel (0, 0), which in
OpenCV pixel-centre coordinates is (-0.5, -0.5); its corner (W, H) is (W - 0.5, H - 0.5). The quad's
four reference-image points are where those texture corners (0, 0), (W, 0), (W, H), (0, H) lie,
i.e. the material's edges, not the centres of its outermost pixels. So texture pixel (i, j) (centre
at (i, j)) samples the reference at ``T @ (i, j, 1)`` with ``T`` the homography sending
(-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5) to the corners
(:func:`texture_to_reference`).

Perspective-correct: every texture pixel is sampled through that homography (OpenCV's
``warpPerspective`` with the inverse map), never through a piecewise-affine approximation.

Anti-aliased where it minifies: one texture pixel may cover several reference pixels (a texture
smaller than the sample, or the near side of a tilted view). The texture is then rendered at ``s``
times its size (``s = ceil`` of the largest local minification over the quad, from the homography's
Jacobian on a grid, capped at ``max_supersample``) and reduced with ``INTER_AREA`` by the integer
factor ``s``, which averages each ``s x s`` block exactly: a box filter over the texture pixel's
footprint. The supersampled texture follows the same corner convention, so the block of texture
pixel (i, j) is centred on (i, j) and nothing shifts. Samples are bicubic by default
(``interpolation``; bilinear blurs a near 1:1 resampling visibly), clipped to the image's range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Image, Quad, jsonable
from difftex.capture import Capture
from difftex.errors import StageError
from difftex.params import Param, StageConfig, check_product
from difftex.stage import Stage

from . import finish

#: sampling filters; bicubic reproduces a smooth texture from a near 1:1 view with about a third
#: of bilinear's error (bilinear blurs), Lanczos a little better still but rings at sharp edges
INTERPOLATIONS = {
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "lanczos": cv2.INTER_LANCZOS4,
}
#: the largest supersampling factor (a 1:8 minification is averaged over 64 samples per pixel)
DEFAULT_MAX_SUPERSAMPLE = 8
#: supersampled pixels rendered at a time (strips of texture rows keep memory bounded)
STRIP_SAMPLES = 1 << 22
#: longest texture side: a side given alone (the other from the aspect) stays within MAX_TEXELS
#: for aspects up to 4
MAX_SIDE = 4096
#: most texels of a texture: a run holds some 40 bytes per texel at its peak (the texture, its
#: coverage, their copies for the outputs and PNGs), so 2^24 texels stay under about 1 GB
MAX_TEXELS = 1 << 24


def texture_to_reference(corners, size) -> np.ndarray:
    """Homography (3 x 3, float64) from texture pixel coordinates of a ``size = (W, H)`` texture
    to reference-image pixels, with the texture's corners (0,0), (W,0), (W,H), (0,H) (at
    pixel-centre coordinates (-0.5, -0.5) ... (W - 0.5, H - 0.5)) on ``corners``.

    The exact four-point solution (what ``cv2.getPerspectiveTransform`` computes), solved in
    float64. Raises ValueError for a degenerate quad.
    """
    w, h = int(size[0]), int(size[1])
    src = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    dst = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    A = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(src, dst)):
        A[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        A[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * i], b[2 * i + 1] = u, v
    try:
        p = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        raise ValueError(f"degenerate quad {dst.tolist()}") from None
    return np.append(p, 1.0).reshape(3, 3)


def minification(T, size, samples: int = 9) -> float:
    """Largest local minification of ``T`` (texture -> reference) over a ``size`` texture:
    the largest singular value of its Jacobian (reference px per texture px) on a
    ``samples x samples`` grid."""
    w, h = int(size[0]), int(size[1])
    xs = np.linspace(-0.5, w - 0.5, samples)
    ys = np.linspace(-0.5, h - 0.5, samples)
    gx, gy = np.meshgrid(xs, ys)
    x, y = gx.ravel(), gy.ravel()
    num_u = T[0, 0] * x + T[0, 1] * y + T[0, 2]
    num_v = T[1, 0] * x + T[1, 1] * y + T[1, 2]
    den = T[2, 0] * x + T[2, 1] * y + T[2, 2]
    u, v = num_u / den, num_v / den
    J = np.empty((len(x), 2, 2))
    J[:, 0, 0] = (T[0, 0] - u * T[2, 0]) / den
    J[:, 0, 1] = (T[0, 1] - u * T[2, 1]) / den
    J[:, 1, 0] = (T[1, 0] - v * T[2, 0]) / den
    J[:, 1, 1] = (T[1, 1] - v * T[2, 1]) / den
    return float(np.linalg.svd(J, compute_uv=False)[:, 0].max())


def supersample_factor(corners, size, max_supersample: int = DEFAULT_MAX_SUPERSAMPLE) -> int:
    """The integer supersampling factor that :func:`reproject` uses (1 when it magnifies)."""
    m = minification(texture_to_reference(corners, size), size)
    return int(min(max(math.ceil(m - 1e-6), 1), max(int(max_supersample), 1)))


def default_size(corners, aspect: float) -> tuple[int, int]:
    """Texture size without upsampling: width = the longer of the quad's top and bottom edges
    (reference px), height = width / aspect (both at least 1)."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    width = max(np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[3]))
    w = max(int(round(width)), 1)
    return w, max(int(round(w / aspect)), 1)


def texture_size(
    corners, aspect: float, width: int | None = None, height: int | None = None
) -> tuple[int, int]:
    """(W, H): both given -> as given; one given -> the other from ``aspect``; none ->
    :func:`default_size`."""
    if width is not None and height is not None:
        return int(width), int(height)
    if width is not None:
        return int(width), max(int(round(width / aspect)), 1)
    if height is not None:
        return max(int(round(height * aspect)), 1), int(height)
    return default_size(corners, aspect)


def reproject(
    image,
    corners,
    size,
    interpolation: str = "cubic",
    max_supersample: int = DEFAULT_MAX_SUPERSAMPLE,
) -> np.ndarray:
    """The quad ``corners`` of ``image`` as a ``size = (W, H)`` texture (float32, channels kept).

    ``corners``: (4, 2) reference points of the texture's corners (0,0), (W,0), (W,H), (0,H)
    (module doc for the exact convention). Samples outside the image repeat its border pixels.
    Supersampled by :func:`supersample_factor` and box-reduced when the map minifies, in strips
    of texture rows (:data:`STRIP_SAMPLES` supersamples each) so memory stays bounded.
    """
    img = np.asarray(image, dtype=np.float32)
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ValueError(f"texture size must be positive, got {size}")
    s = supersample_factor(corners, (w, h), max_supersample)
    T = texture_to_reference(corners, (w * s, h * s))
    flags = INTERPOLATIONS[interpolation] | cv2.WARP_INVERSE_MAP
    out = np.empty((h, w) + img.shape[2:], dtype=np.float32)
    rows = max(1, STRIP_SAMPLES // (w * s * s))
    for r0 in range(0, h, rows):
        r1 = min(r0 + rows, h)
        shift = np.array([[1.0, 0, 0], [0, 1.0, r0 * s], [0, 0, 1.0]])
        strip = cv2.warpPerspective(
            img, T @ shift, (w * s, (r1 - r0) * s), flags=flags, borderMode=cv2.BORDER_REPLICATE
        )
        if s > 1:
            strip = cv2.resize(strip, (w, r1 - r0), interpolation=cv2.INTER_AREA)
        out[r0:r1] = strip.reshape(out[r0:r1].shape)
    if interpolation != "linear" and img.size:
        np.clip(out, float(img.min()), float(img.max()), out=out)  # no cubic/Lanczos overshoot
    return out


def texture_coverage(image_shape, corners, size) -> np.ndarray:
    """Bool (H, W) of texture pixels whose centre maps inside the reference image (computed in
    strips of rows, STRIP_SAMPLES texels each, so its float64 temporaries stay small)."""
    w, h = int(size[0]), int(size[1])
    T = texture_to_reference(corners, (w, h))
    ih, iw = image_shape[:2]
    inside = np.empty((h, w), dtype=bool)
    rows = max(1, STRIP_SAMPLES // max(w, 1))
    for r0 in range(0, h, rows):
        r1 = min(r0 + rows, h)
        ys, xs = np.mgrid[r0:r1, 0:w]
        hom = np.stack([xs.ravel(), ys.ravel(), np.ones(w * (r1 - r0))]).T @ T.T
        uv = hom[:, :2] / hom[:, 2:3]
        inside[r0:r1] = (
            (uv[:, 0] >= -0.5)
            & (uv[:, 0] <= iw - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] <= ih - 0.5)
        ).reshape(r1 - r0, w)
    return inside


@dataclass(frozen=True)
class WarpConfig(StageConfig):
    """``reprojector.warp``'s parameters, typed (see :attr:`WarpReprojector.params`)."""

    width: int | None
    height: int | None
    interpolation: str
    max_supersample: int
    power_of_two: bool


def check_texture_params(params: dict) -> None:
    """Load-time bound of width x height (each side is bounded by its Param)."""
    check_product(params, ("width", "height"), MAX_TEXELS, "texels")


def checked_quad(stage_id: str, capture: Capture, quad: Quad) -> tuple[np.ndarray, float]:
    """(corners (4, 2), aspect) of ``quad``; a :class:`StageError` if they are not finite."""
    corners = np.asarray(quad.corners, dtype=np.float64).reshape(4, 2)
    aspect = float(quad.aspect)
    if not np.all(np.isfinite(corners)) or not (np.isfinite(aspect) and aspect > 0):
        raise StageError(
            f"{stage_id}: the fitted quad is degenerate (corners "
            f"{corners.tolist()}, aspect {aspect})",
            capture.yaml_path,
            fix="check the fitter's debug picture",
        )
    return corners, aspect


def checked_texture_size(
    stage_id: str, capture: Capture, corners, aspect: float, config: WarpConfig
) -> tuple[int, int]:
    """:func:`texture_size` (sides rounded to powers of two with ``power_of_two``), refused
    (StageError) when the side derived from the aspect takes the texture past MAX_SIDE or
    MAX_TEXELS (the load-time check only sees given sides)."""
    size = texture_size(corners, aspect, config.width, config.height)
    size = finish.finished_size(size, config.power_of_two, MAX_SIDE)
    if max(size) > MAX_SIDE or size[0] * size[1] > MAX_TEXELS:
        raise StageError(
            f"{stage_id}: a {size[0]}x{size[1]} texture (aspect {aspect:.3g}) is "
            f"beyond {MAX_SIDE} px a side or {MAX_TEXELS} texels",
            capture.yaml_path,
            fix="give a smaller width or height",
        )
    return size


def texture_record(corners, aspect: float, size, s: int, coverage: np.ndarray) -> dict:
    """What both reprojectors record: size, aspect, supersampling, minification, the part of
    the texture outside the reference image."""
    T = texture_to_reference(corners, size)
    return {
        "texture_size": list(size),
        "aspect": aspect,
        "supersample": s,
        "minification": round(minification(T, size), 4),
        "outside_image_fraction": round(float(1.0 - coverage.mean()), 5),
    }


def warn_outside(ctx, coverage: np.ndarray) -> None:
    if not coverage.all():
        ctx.warn(
            f"{1.0 - coverage.mean():.1%} of the texture lies outside the reference "
            "image (border pixels repeated there)"
        )


#: the texture size params every reprojector shares (checked by :func:`check_texture_params`)
TEXTURE_SIZE_PARAMS = (
    Param(
        "width",
        "int",
        None,
        "texture width in pixels; null = from height and the "
        "aspect, or (both null) the quad's longer top/bottom edge (no upsampling)",
        minimum=1,
        maximum=MAX_SIDE,
        nullable=True,
    ),
    Param(
        "height",
        "int",
        None,
        f"texture height in pixels; null = width / aspect (width x height at most {MAX_TEXELS})",
        minimum=1,
        maximum=MAX_SIDE,
        nullable=True,
    ),
)


class WarpReprojector(Stage):
    """``reprojector.warp``: the reference (OpenCV) reprojector; see the module doc."""

    name = "reprojector.warp"
    summary = "perspective-correct, anti-aliased warp of the fitted quad to a rectangular texture"
    inputs = {"capture": Capture, "diffuse": Image, "quad": Quad}
    outputs = {"texture": Image, "tileable": Image}
    products = {"texture": "texture.png", "tileable": "texture_tileable.png"}
    params = (
        TEXTURE_SIZE_PARAMS
        + (
            Param(
                "interpolation",
                "str",
                "cubic",
                "sampling filter (linear, cubic, lanczos)",
                choices=tuple(INTERPOLATIONS),
            ),
            Param(
                "max_supersample",
                "int",
                DEFAULT_MAX_SUPERSAMPLE,
                "largest supersampling factor against aliasing where the texture minifies",
                minimum=1,
                maximum=32,
            ),
        )
        + finish.PARAMS
    )
    version = "1"

    check_params = staticmethod(check_texture_params)

    def run(self, ctx, capture, diffuse, quad):
        config = WarpConfig.from_params(ctx.params)
        corners, aspect = checked_quad(ctx.stage_id, capture, quad)
        size = checked_texture_size(ctx.stage_id, capture, corners, aspect, config)
        s = supersample_factor(corners, size, config.max_supersample)
        texture = reproject(
            diffuse.pixels, corners, size, config.interpolation, config.max_supersample
        )
        coverage = texture_coverage(diffuse.pixels.shape, corners, size)
        ctx.record.update(jsonable(texture_record(corners, aspect, size, s, coverage)))
        warn_outside(ctx, coverage)
        ctx.debug("texture", np.clip(texture, 0.0, 1.0))
        return finish.finish(
            Image(
                texture.astype(np.float32),
                valid=coverage,
                info={"texture_size": list(size), "supersample": s},
            ),
            ctx.params,
            aspect,
        )
