"""How well a warped frame resolves each reference pixel: the Jacobian of the reference -> frame
map of a homography.

A frame seen at a grazing angle, warped onto the reference, is an enlargement of fewer pixels;
``compositor.robust_min`` weights each sample by its frame's resolution there
(:func:`warp_resolution`) and undoes vignetting at the frame coordinates (:func:`inverse_map`).
"""

from __future__ import annotations

import numpy as np


def inverse_map(H: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Frame coordinates (qx, qy) of reference pixels (xs, ys) under ``H`` (frame -> reference),
    and the 2 x 2 Jacobian entries of that inverse map (a, b, c, d) = d(qx, qy)/d(x, y)."""
    G = np.linalg.inv(np.asarray(H, np.float64))
    G = G / G[2, 2]
    u = G[0, 0] * xs + G[0, 1] * ys + G[0, 2]
    v = G[1, 0] * xs + G[1, 1] * ys + G[1, 2]
    w = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    qx, qy = u / w, v / w
    a = (G[0, 0] - qx * G[2, 0]) / w
    b = (G[0, 1] - qx * G[2, 1]) / w
    c = (G[1, 0] - qy * G[2, 0]) / w
    d = (G[1, 1] - qy * G[2, 1]) / w
    return qx, qy, (a, b, c, d)


def warp_resolution(H: np.ndarray, width: int, rows: tuple[int, int]) -> np.ndarray:
    """Reference function: how well a frame resolves each reference pixel of ``rows`` = (r0, r1).

    The smallest singular value of the Jacobian of the reference -> frame map: the number of
    frame pixels along the reference's worst-resolved direction per reference pixel. Below 1 the
    warped frame is an enlargement there (blurred along that direction); the reference itself
    is 1 everywhere. float32 (r1 - r0, width).
    """
    ys, xs = np.mgrid[rows[0] : rows[1], 0:width].astype(np.float64)
    _, _, (a, b, c, d) = inverse_map(H, xs, ys)
    frob = a * a + b * b + c * c + d * d
    det = a * d - b * c
    disc = np.sqrt(np.maximum(frob * frob - 4 * det * det, 0.0))
    return np.sqrt(np.maximum((frob - disc) / 2.0, 0.0)).astype(np.float32)


__all__ = ["inverse_map", "warp_resolution", "warp_resolution_f32"]


def warp_resolution_f32(
    H: np.ndarray, width: int, rows: tuple[int, int], cols: tuple[int, int] | None = None
) -> np.ndarray:
    """:func:`warp_resolution` in float32 over broadcast row and column coordinates: the
    same figure within a few parts in a million (the compositor computes it for every frame
    and band, where the float64 grids cost more than the warp).

    The smallest singular value is taken as ``sqrt(2 det^2 / (frob + disc))``, the product
    form of ``(frob - disc) / 2``, which has no cancellation where the map is strongly
    anisotropic (grazing views). ``cols`` = (c0, c1): only those columns (default all
    ``width``)."""
    G = np.linalg.inv(np.asarray(H, np.float64))
    G = (G / G[2, 2]).astype(np.float32)
    c0, c1 = cols if cols is not None else (0, width)
    xs = np.arange(c0, c1, dtype=np.float32)[None, :]
    ys = np.arange(rows[0], rows[1], dtype=np.float32)[:, None]
    w = G[2, 0] * xs + (G[2, 1] * ys + G[2, 2])
    w = np.where(np.abs(w) < np.float32(1e-12), np.float32(1e-12), w)
    inv_w = np.float32(1.0) / w
    qx = (G[0, 0] * xs + (G[0, 1] * ys + G[0, 2])) * inv_w
    qy = (G[1, 0] * xs + (G[1, 1] * ys + G[1, 2])) * inv_w
    a = (G[0, 0] - qx * G[2, 0]) * inv_w
    b = (G[0, 1] - qx * G[2, 1]) * inv_w
    c = (G[1, 0] - qy * G[2, 0]) * inv_w
    d = (G[1, 1] - qy * G[2, 1]) * inv_w
    frob = a * a + b * b + c * c + d * d
    det = a * d - b * c
    disc = np.sqrt(np.maximum(frob * frob - 4 * det * det, np.float32(0.0)))
    total = frob + disc
    safe = np.where(total > 0, total, np.float32(1.0))
    return np.where(total > 0, np.sqrt(2 * det * det / safe), np.float32(0.0)).astype(
        np.float32, copy=False
    )
