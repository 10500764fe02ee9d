"""The box ``compositor.robust_min`` combines with ``region: sample``: the sample's bounding box
in the reference frame, with a margin, found by the flood-fill segmentation of the reference
itself (:func:`~difftex.plugins.align.ecc.sample_region`, highlights and all).

Only the sample's pixels reach the texture and the metrics (``diffuse_mse`` is taken inside the
material quad), so the robust envelope, the stage's cost, is spent there; the background gets
the plain minimum (:meth:`~.bands.BandLoader.minimum`). The box is the whole image when the
segmentation fails or finds too little (as for the ECC refinement), or when the box would cover
most of the image anyway (:data:`MAX_WINDOW_FRACTION`).
"""

from __future__ import annotations

import numpy as np

from difftex.plugins.align.ecc import sample_region

#: pixels added on every side of the sample's bounding box: the flood fill of a frame with
#: highlights can stop a few pixels short of the outline, and the fitted rectangle and the
#: segmentation of the composite both look a little beyond it
WINDOW_MARGIN_PX = 24
#: a box covering more of the image than this is widened to the whole image (the saving would
#: not pay for the seam between envelope and minimum)
MAX_WINDOW_FRACTION = 0.8


def sample_window(reference: np.ndarray) -> tuple[tuple[int, int, int, int] | None, str]:
    """``((x0, y0, x1, y1), how)``: the box to combine, or ``(None, how)`` for the whole image."""
    mask, how = sample_region(reference, 0)
    height, width = mask.shape
    if mask.all():
        return None, how
    ys, xs = np.nonzero(mask)
    m = WINDOW_MARGIN_PX
    x0, x1 = max(0, int(xs.min()) - m), min(width, int(xs.max()) + 1 + m)
    y0, y1 = max(0, int(ys.min()) - m), min(height, int(ys.max()) + 1 + m)
    fraction = (x1 - x0) * (y1 - y0) / float(width * height)
    if fraction > MAX_WINDOW_FRACTION:
        return None, f"whole image (the sample's box covers {fraction:.0%} of it)"
    return (x0, y0, x1, y1), how


__all__ = ["sample_window", "WINDOW_MARGIN_PX", "MAX_WINDOW_FRACTION"]
