"""A synthetic three-photo capture of a glossy book cover (issue 17, item 4), for tests.

Frame 0 (the reference) is frontal with a saturating flash glare over the cover; frame 1 is
slightly oblique with its glare elsewhere; frame 2 sees the cover strongly from the side and only
about 60 % of it, without glare over the reference's glare spot. Frames differ in exposure
(gains 0.9..1.1), carry sensor noise and are stored as JPEG. No IMU orientation: the capture
format allows frames without one.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

W, H = 320, 240
#: the cover's rectangle in the reference (x0, y0, x1, y1) and the table's grey around it
COVER = (28, 18, 292, 222)
TABLE = 0.06
#: the reference's glare: centre (reference pixels), radius (px), peak (linear, clips the core)
GLARE = ((150.0, 110.0), 18.0, 1.2)


def cover_texture(seed: int = 7, size=(W, H)) -> np.ndarray:
    """The true albedo (sRGB-encoded BGR float32 in about [0.1, 0.7]): multi-scale tinted noise
    plus a few printed bars, so alignment and NCC have structure at several scales."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w, 3), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        noise = rng.random((h, w)).astype(np.float32)
        img += (cv2.GaussianBlur(noise, (0, 0), sigma) - 0.5)[..., None] * sigma
    tint = np.array([0.8, 1.0, 1.2], np.float32)  # a warm print: shared structure, tinted
    img = 0.4 + img * (0.12 / img.std()) * tint
    for k in range(6):  # printed title bars
        y = 30 + 35 * k
        img[y : y + 8, 40 + 10 * k : 200 + 12 * k] *= 0.5
    img = np.clip(img, 0.1, 0.7)
    x0, y0, x1, y1 = COVER
    table = np.full_like(img, TABLE)  # a plain table around the cover, for the segmenter
    table[y0:y1, x0:x1] = img[y0:y1, x0:x1]
    return table.astype(np.float32)


#: frame -> reference homographies (reference pixels = H @ frame pixels)
def homographies() -> list[np.ndarray]:
    oblique = np.array([[1.0, 0.05, 2.0], [0.02, 1.0, 3.0], [4e-4, 0.0, 1.0]])
    side = np.array([[1.15, 0.0, 80.0], [0.05, 1.1, -10.0], [1.4e-3, 0.0, 1.0]])
    return [np.eye(3), oblique, side]


GAINS = (1.0, 0.92, 1.08)
#: each frame's glare centre in reference pixels (frame 2's lies off the reference's glare)
CENTRES = (GLARE[0], (70.0, 170.0), (290.0, 60.0))


def glare(centre, radius=GLARE[1], peak=GLARE[2], size=(W, H)) -> np.ndarray:
    """An additive Gaussian flash glare (linear units), H x W x 1."""
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]].astype(np.float32)
    r2 = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2
    return (peak * np.exp(-r2 / (2 * radius**2)))[..., None].astype(np.float32)


def to_linear(e):
    return np.where(e <= 0.04045, e / 12.92, ((e + 0.055) / 1.055) ** 2.4)


def to_srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def render_frames(seed: int = 3) -> list[np.ndarray]:
    """The three photos (sRGB float, before JPEG): albedo x gain + glare, in linear, noisy."""
    rng = np.random.default_rng(seed)
    albedo = to_linear(cover_texture())
    frames = []
    for Hk, gain, centre in zip(homographies(), GAINS, CENTRES):
        lit = albedo * gain + glare(centre)  # in reference coordinates
        # frame(x) = reference(Hk x); beyond the reference's view the table goes on
        img = cv2.warpPerspective(
            lit.astype(np.float32),
            Hk,
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(float(to_linear(TABLE)),) * 3,
        )
        img = img + rng.normal(0, 0.004, img.shape)
        frames.append(to_srgb(img).astype(np.float32))
    return frames


def write_book_capture(root: Path, quality: int = 92) -> Path:
    """The capture directory (JPEG frames, no orientations, reference 0)."""
    root = Path(root)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    entries = []
    for k, img in enumerate(render_frames()):
        name = f"frames/{k:04d}.jpg"
        cv2.imwrite(
            str(root / name),
            np.clip(np.rint(img * 255), 0, 255).astype(np.uint8),
            [cv2.IMWRITE_JPEG_QUALITY, quality],
        )
        entries.append({"image": name})
    doc = {"difftex_capture": 1, "reference": 0, "frames": entries}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


def glare_area(threshold: float = 0.1) -> np.ndarray:
    """Reference pixels where the reference's glare adds more than ``threshold`` (linear)."""
    return glare(GLARE[0])[..., 0] > threshold


def glare_left(texture: np.ndarray) -> float:
    """Mean excess of ``texture`` (reference-aligned sRGB float) over the true albedo inside the
    reference's glare area, as a ratio to the reference frame's excess there (1: glare kept)."""
    truth = cover_texture()
    area = glare_area()
    reference = render_frames()[0]
    excess = float((texture - truth).mean(axis=2)[area].mean())
    return excess / float((reference - truth).mean(axis=2)[area].mean())
