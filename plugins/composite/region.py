"""The box ``compositor.robust_min`` combines with ``region: sample``: the sample's bounding box
in the reference frame, with a margin, found by the flood-fill segmentation of the reference
itself (:func:`~difftex.plugins.align.ecc.sample_region`, highlights and all).

Only the sample's pixels reach the texture and the metrics (``diffuse_mse`` is taken inside the
material quad), so the robust envelope, the stage's cost, is spent there; the background gets
the mean of the samples near the lowest (:meth:`~.bands.BandLoader.low_mean`), levelled to the
envelope along the box's edge (:func:`level_offset`). The box is the whole image when the
segmentation fails or finds too little (as for the ECC refinement), or when the box would cover
most of the image anyway (:data:`MAX_WINDOW_FRACTION`).
"""

from __future__ import annotations

import cv2
import numpy as np

from difftex.plugins.align.ecc import sample_region

#: pixels added on every side of the sample's bounding box: the flood fill of a frame with
#: highlights can stop a few pixels short of the outline, and the fitted rectangle and the
#: segmentation of the composite both look a little beyond it
WINDOW_MARGIN_PX = 24
#: a box covering more of the image than this is widened to the whole image (the saving would
#: not pay for a seam between the envelope and the background's fill)
MAX_WINDOW_FRACTION = 0.8
#: width of the strip inside the box's edge (and as far from the sample) where the background's
#: fill is levelled to the envelope (:func:`level_offset`)
EDGE_STRIP_PX = 12


def sample_window(
    reference: np.ndarray,
) -> tuple[tuple[int, int, int, int] | None, str, np.ndarray]:
    """``((x0, y0, x1, y1), how, mask)``: the box to combine, or ``(None, how, mask)`` for the
    whole image; ``mask`` is the sample as found."""
    mask, how = sample_region(reference, 0)
    height, width = mask.shape
    if mask.all():
        return None, how, mask
    ys, xs = np.nonzero(mask)
    m = WINDOW_MARGIN_PX
    x0, x1 = max(0, int(xs.min()) - m), min(width, int(xs.max()) + 1 + m)
    y0, y1 = max(0, int(ys.min()) - m), min(height, int(ys.max()) + 1 + m)
    fraction = (x1 - x0) * (y1 - y0) / float(width * height)
    if fraction > MAX_WINDOW_FRACTION:
        return None, f"whole image (the sample's box covers {fraction:.0%} of it)", mask
    return (x0, y0, x1, y1), how, mask


def edge_strip(
    window: tuple[int, int, int, int], sample: np.ndarray, width_px: int = EDGE_STRIP_PX
) -> np.ndarray:
    """The pixels inside ``window`` within ``width_px`` of its edge and at least
    ``width_px`` from the ``sample`` mask: background on both sides of the box's edge."""
    x0, y0, x1, y1 = window
    strip = np.zeros(sample.shape, bool)
    strip[y0:y1, x0:x1] = True
    strip[y0 + width_px : y1 - width_px, x0 + width_px : x1 - width_px] = False
    r = int(width_px)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    near = cv2.dilate(sample.astype(np.uint8), kernel).astype(bool)
    return strip & ~near


def level_offset(
    envelope: np.ndarray, fill: np.ndarray, covered: np.ndarray, strip: np.ndarray
) -> np.ndarray:
    """Per channel, the median of ``envelope - fill`` over the covered pixels of ``strip``
    (0 where the strip is empty): what lifts (or lowers) the background's fill to the level
    the envelope reads just inside the box, so that no step marks the box's edge (the
    envelope's glare prior leans below the samples' mean wherever a glare floor lies)."""
    use = strip & covered
    if not use.any():
        return np.zeros(envelope.shape[-1], np.float32)
    return np.median(envelope[use] - fill[use], axis=0).astype(np.float32)


__all__ = [
    "sample_window",
    "edge_strip",
    "level_offset",
    "WINDOW_MARGIN_PX",
    "MAX_WINDOW_FRACTION",
    "EDGE_STRIP_PX",
]
