"""Albedo and roughness textures: image files or seeded procedural generators.

Every generator returns sRGB values in [0, 1] at the requested texel resolution; :func:`albedo`
then quantises to 8 bits so that ``albedo.png`` *is* the albedo the renderer used (no hidden
precision). Every texture finishes with a Gaussian blur of ``blur_texels`` (default 1 texel, about
1.3 reference pixels: the softness of a camera-resolution scan). The renderer treats a texture as
a bilinear function; a band-limited albedo keeps the reference image and the resampled texture
within a fraction of a level of each other, so resampling the truth (as metrics do) costs little.
All arrays are RGB (channels last); BGR only appears where OpenCV reads or writes files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .colour import srgb_to_linear

GENERATORS = ("constant", "checker", "tiles", "wood", "page", "stone", "noise", "marks")


@dataclass
class TextureSpec:
    """An albedo (or grey map) source: ``generator`` with its options, or an ``image`` file."""

    generator: str | None = None
    image: Path | None = None
    colors: list = field(default_factory=list)  # sRGB triples in [0, 1]
    scale_m: float | None = None  # feature size
    contrast: float = 1.0
    seed: int = 0
    blur_texels: float = 1.0  # band limit (Gaussian sigma, texels)


def _value_noise(rng, shape, cells, octaves=4, persistence=0.5) -> np.ndarray:
    """Smooth noise in [0, 1]: bicubically upsampled random grids, ``cells`` across at octave 0."""
    h, w = shape
    total = np.zeros(shape, np.float64)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        cx = max(2, int(round(cells * 2**o)))
        cy = max(2, int(round(cells * 2**o * h / w)))
        grid = rng.random((cy + 3, cx + 3))
        up = cv2.resize(
            grid, (w + int(3 * w / cx), h + int(3 * h / cy)), interpolation=cv2.INTER_CUBIC
        )
        oy, ox = int(1.5 * h / cy), int(1.5 * w / cx)
        total += amp * up[oy : oy + h, ox : ox + w]
        norm += amp
        amp *= persistence
    total /= norm
    lo, hi = np.percentile(total, [1, 99])
    return np.clip((total - lo) / max(hi - lo, 1e-9), 0, 1)


def _mix(a, b, t) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a + (b - a) * np.asarray(t)[..., None]


def _colors(spec: TextureSpec, defaults) -> list:
    cols = [list(map(float, c)) for c in spec.colors] or defaults
    while len(cols) < len(defaults):
        cols.append(defaults[len(cols)])
    return cols


def _coords(shape, size_m):
    h, w = shape
    xs = (np.arange(w) + 0.5) / w * size_m[0]
    ys = (np.arange(h) + 0.5) / h * size_m[1]
    return np.meshgrid(xs, ys)


def _checker(spec, shape, size_m, rng):
    c = _colors(spec, [[0.85, 0.85, 0.8], [0.15, 0.15, 0.2]])
    cell = spec.scale_m or min(size_m) / 6
    x, y = _coords(shape, size_m)
    t = ((np.floor(x / cell) + np.floor(y / cell)) % 2).astype(float)
    return _mix(c[0], c[1], t)


def _tiles(spec, shape, size_m, rng):
    c = _colors(spec, [[0.78, 0.62, 0.48], [0.55, 0.35, 0.25], [0.9, 0.88, 0.82]])
    cell = spec.scale_m or min(size_m) / 4
    grout = cell * 0.06
    x, y = _coords(shape, size_m)
    ix, iy = np.floor(x / cell).astype(int), np.floor(y / cell).astype(int)
    n = (ix.max() + 1) * (iy.max() + 1)
    tile_t = rng.random(n)[(iy * (ix.max() + 1) + ix)]
    base = _mix(c[0], c[1], tile_t * spec.contrast)
    mottle = _value_noise(rng, shape, size_m[0] / cell * 3, octaves=3)
    base = base * (0.9 + 0.2 * mottle[..., None])
    fx, fy = x / cell - ix, y / cell - iy
    edge = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * cell
    is_grout = np.clip((grout / 2 - edge) / (grout / 2) + 0.5, 0, 1)
    return _mix(base, np.broadcast_to(c[2], base.shape), is_grout)


def _wood(spec, shape, size_m, rng):
    """Flat-sawn wood: warped growth rings plus fine grain streaks along the board (x)."""
    c = _colors(spec, [[0.72, 0.50, 0.30], [0.45, 0.26, 0.13]])
    period = spec.scale_m or min(size_m) / 14
    h, w = shape
    x, y = _coords(shape, size_m)
    warp = _value_noise(rng, shape, 3, octaves=4)
    phase = (y + 0.6 * period * 3 * warp + 0.02 * x) / period
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    streak_cells = max(4, int(size_m[1] / period * 6))
    streaks = cv2.resize(
        rng.random((streak_cells, max(2, streak_cells // 12))),
        (w, h),
        interpolation=cv2.INTER_CUBIC,
    )
    t = np.clip(spec.contrast * (rings**2.5 * 0.75 + 0.25 * streaks), 0, 1)
    return _mix(c[0], c[1], t)


def _page(spec, shape, size_m, rng):
    """Printed page: off-white paper with rows of dark, letter-like strokes ("words")."""
    c = _colors(spec, [[0.93, 0.92, 0.88], [0.08, 0.08, 0.1]])
    h, w = shape
    ss = 3
    ink = np.zeros((h * ss, w * ss), np.uint8)
    px_per_m = w * ss / size_m[0]
    line = (spec.scale_m or min(size_m) / 16) * px_per_m
    glyph = line * 0.55
    thick = max(1, int(round(glyph * 0.13)))
    margin = 0.08 * w * ss
    yline = margin + line
    while yline < h * ss - margin:
        x = margin + rng.random() * glyph
        while x < w * ss - margin - glyph:
            for _ in range(int(rng.integers(2, 8))):
                if x > w * ss - margin - glyph:
                    break
                gx, gy = x, yline
                for _s in range(int(rng.integers(1, 4))):
                    x0 = gx + rng.random() * glyph * 0.6
                    y0 = gy - rng.random() * glyph
                    x1 = gx + rng.random() * glyph * 0.6
                    y1 = gy - rng.random() * glyph * (0.2 + 0.8 * rng.random())
                    cv2.line(ink, (int(x0), int(y0)), (int(x1), int(y1)), 255, thick, cv2.LINE_AA)
                x += glyph * 0.75
            x += glyph * 0.7
        yline += line
    t = cv2.resize(ink.astype(np.float32) / 255, (w, h), interpolation=cv2.INTER_AREA)
    paper = _value_noise(rng, shape, 20, octaves=3)
    base = _mix(c[0], np.asarray(c[0]) * 0.94, paper)
    return _mix(base, np.broadcast_to(c[1], base.shape), np.clip(t * spec.contrast, 0, 1))


def _stone(spec, shape, size_m, rng):
    """Veined stone (marble-like): mottled base with soft, turbulent dark veins."""
    c = _colors(spec, [[0.86, 0.85, 0.82], [0.38, 0.38, 0.42], [0.72, 0.7, 0.66]])
    scale = spec.scale_m or min(size_m) / 2
    x, y = _coords(shape, size_m)
    turb = _value_noise(rng, shape, size_m[0] / scale * 1.2, octaves=5, persistence=0.55)
    mottle = _value_noise(rng, shape, size_m[0] / scale * 4, octaves=3)
    veins = np.abs(np.sin((x + 0.5 * y) / scale * np.pi + 5.0 * turb))
    vein = np.clip(1 - veins / 0.35, 0, 1) ** 2
    fine = np.abs(np.sin((x - 0.8 * y) / scale * 2.3 * np.pi + 7.0 * turb))
    vein = np.maximum(vein, 0.5 * np.clip(1 - fine / 0.12, 0, 1))
    base = _mix(c[0], c[2], mottle)
    return _mix(base, np.broadcast_to(c[1], base.shape), np.clip(vein * spec.contrast, 0, 1))


def _noise(spec, shape, size_m, rng):
    c = _colors(spec, [[0.6, 0.55, 0.5], [0.3, 0.28, 0.26]])
    scale = spec.scale_m or min(size_m) / 40
    t = _value_noise(rng, shape, size_m[0] / scale, octaves=3, persistence=0.6)
    return _mix(c[0], c[1], np.clip(0.5 + (t - 0.5) * spec.contrast, 0, 1))


def _marks(spec, shape, size_m, rng):
    """Printed feature pattern for a base plate: random dots, rings, crosses and bars."""
    c = _colors(spec, [[0.8, 0.8, 0.78], [0.1, 0.1, 0.12]])
    h, w = shape
    ss = 3
    ink = np.zeros((h * ss, w * ss), np.uint8)
    px_per_m = w * ss / size_m[0]
    size = (spec.scale_m or min(size_m) / 25) * px_per_m
    count = int(w * ss * h * ss / (size * size) / 6)
    thick = max(1, int(round(size * 0.15)))
    for _ in range(count):
        x, y = rng.random() * w * ss, rng.random() * h * ss
        s = size * (0.5 + rng.random())
        kind = rng.integers(4)
        if kind == 0:
            cv2.circle(ink, (int(x), int(y)), int(s / 2), 255, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(ink, (int(x), int(y)), int(s / 2), 255, thick, cv2.LINE_AA)
        elif kind == 2:
            for dx, dy in ((s / 2, 0), (0, s / 2)):
                cv2.line(
                    ink,
                    (int(x - dx), int(y - dy)),
                    (int(x + dx), int(y + dy)),
                    255,
                    thick,
                    cv2.LINE_AA,
                )
        else:
            a = rng.random() * np.pi
            dx, dy = np.cos(a) * s, np.sin(a) * s
            cv2.line(
                ink, (int(x - dx), int(y - dy)), (int(x + dx), int(y + dy)), 255, thick, cv2.LINE_AA
            )
    t = cv2.resize(ink.astype(np.float32) / 255, (w, h), interpolation=cv2.INTER_AREA)
    return _mix(c[0], c[1], np.clip(t * spec.contrast, 0, 1))


def _constant(spec, shape, size_m, rng):
    c = _colors(spec, [[0.5, 0.5, 0.5]])
    return np.broadcast_to(np.asarray(c[0], float), shape + (3,)).copy()


_FUNCS = {
    "constant": _constant,
    "checker": _checker,
    "tiles": _tiles,
    "wood": _wood,
    "page": _page,
    "stone": _stone,
    "noise": _noise,
    "marks": _marks,
}


def load_image_rgb(path: Path) -> np.ndarray:
    """An 8/16-bit image file as sRGB float RGB in [0, 1]."""
    data = np.fromfile(str(path), np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode image {path}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3][..., ::-1]
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    return img.astype(np.float64) / scale


def _fit_image(img: np.ndarray, shape, size_m) -> np.ndarray:
    """Centre-crop an image to the material's aspect, then resample to ``shape``."""
    h, w = img.shape[:2]
    aspect = size_m[0] / size_m[1]
    if w / h > aspect:
        nw = int(round(h * aspect))
        img = img[:, (w - nw) // 2 : (w - nw) // 2 + nw]
    else:
        nh = int(round(w / aspect))
        img = img[(h - nh) // 2 : (h - nh) // 2 + nh]
    down = img.shape[1] > shape[1]
    return cv2.resize(
        img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA if down else cv2.INTER_CUBIC
    )


def srgb_texture(spec: TextureSpec, shape: tuple[int, int], size_m, seed: int) -> np.ndarray:
    """sRGB float image (H x W x 3) of a texture spec, band-limited by ``blur_texels``."""
    if spec.image is not None:
        img = _fit_image(load_image_rgb(spec.image), shape, size_m)
    else:
        rng = np.random.default_rng([seed, spec.seed, GENERATORS.index(spec.generator)])
        img = _FUNCS[spec.generator](spec, shape, size_m, rng)
    img = img.astype(np.float32)
    if spec.blur_texels > 0:
        img = cv2.GaussianBlur(img, (0, 0), spec.blur_texels)
    return np.clip(img, 0, 1)


def albedo(spec: TextureSpec, shape, size_m, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 sRGB image, float linear albedo) of one texture; the two agree exactly."""
    u8 = np.clip(np.rint(srgb_texture(spec, shape, size_m, seed) * 255), 0, 255).astype(np.uint8)
    return u8, srgb_to_linear(u8.astype(np.float64) / 255).astype(np.float32)


def grey_map(spec: TextureSpec, shape, size_m, seed: int, lo: float, hi: float) -> np.ndarray:
    """A scalar map in [lo, hi] (e.g. roughness) from a texture's luminance-like mean."""
    img = srgb_texture(spec, shape, size_m, seed).mean(axis=2)
    if spec.image is None:
        span = img.max() - img.min()
        img = (img - img.min()) / span if span > 1e-9 else np.zeros_like(img)
    return (lo + (hi - lo) * img).astype(np.float32)
