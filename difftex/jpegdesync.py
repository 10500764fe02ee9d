"""Find JPEG pictures that libjpeg decoded out of step without saying so.

JPEG codes each block's DC value (its mean) as the difference from the previous block's of the
same component. A flipped bit in the entropy-coded data usually makes libjpeg emit a few
garbage blocks and then fall back in step, since Huffman codes resynchronise, but the DC
predictor now carries the error: every block from there to the end of the scan (or the next
restart marker) is offset by the same amount, a brighter, darker or tinted band that covers the
rest of the picture. libjpeg does not notice; it prints no warning.

The offset has a shape that natural images do not. The damaged region starts at some MCU
(minimum coded unit) of MCU row ``k`` and takes all later MCUs, so across the horizontal MCU
boundaries the picture steps by the same offset ``delta`` along a staircase: the boundary above
row ``k`` from that MCU to the right edge, the boundary above row ``k + 1`` from the left edge to
that MCU. Together they span exactly the picture's width, at MCU-grid rows, with the same step
in every column and a flat picture on both sides.

:func:`boundary_steps` measures, per MCU column, the step across each boundary (median over
the MCU's columns of the difference between the two rows on either side, in YCbCr, where libjpeg
made the error); :func:`find_dc_desync` looks for a staircase of coherent steps well above what
the same measurement gives between rows that are not on the MCU grid. :func:`mcu_size` reads
the MCU from the frame header. Damage shorter than one MCU row (with restart markers closer than
that) makes no staircase and is not found here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .imageio import jpeg_frame_header

#: smallest offset (8-bit levels, in Y, Cb or Cr) reported; smaller ones barely change a frame
MIN_OFFSET = 2.5
#: the offset must also be this many times the largest staircase found off the MCU grid
CONTROL_MARGIN = 2.0
#: fraction of a staircase's steps that must agree with its median offset
MIN_COHERENCE = 0.75
#: ... for staircases with one part beyond the picture (damage starting in the first MCU row)
MIN_COHERENCE_ONE_SIDED = 0.85
#: an offset this large (levels) may have fewer steps agreeing (MIN_COHERENCE_STRONG) when
#: both parts of the staircase show it in MIN_PART_AGREEING steps or more: a natural edge that
#: lies on the damaged boundary adds its own step to the offset in the columns it covers
STRONG_OFFSET = 10.0
MIN_COHERENCE_STRONG = 0.55
MIN_PART_AGREEING = 3
#: ... and at most this fraction of its steps is flat (near 0: no edge that could hide it)
MAX_FLAT_STRONG = 0.2
#: rows between MCU boundaries used as the controls (never a block boundary for 8-row blocks)
CONTROL_OFFSETS = (3, 5)


@dataclass(frozen=True)
class Desync:
    """A DC desynchronisation: the picture is offset by ``offset`` (Y, Cb, Cr levels) from MCU
    column ``column`` of the MCU row starting at pixel row ``row`` to the end."""

    row: int
    column: int
    offset: tuple[float, float, float]
    coherence: float

    def describe(self) -> str:
        y, cb, cr = self.offset
        return (
            f"colours offset by (Y {y:+.0f}, Cb {cb:+.0f}, Cr {cr:+.0f}) levels from pixel "
            f"row {self.row}, column {self.column} to the end, the mark of desynchronised "
            f"entropy-coded data that libjpeg does not report"
        )


def mcu_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in pixels of the MCU of a baseline or progressive JPEG, from the frame
    header's sampling factors (16 x 16 for 4:2:0, 8 x 8 for 4:4:4 and grey); None when the
    header cannot be read."""
    i = jpeg_frame_header(data)
    if i is None:
        return None
    count = data[i + 9] if i + 9 < len(data) else 0
    factors = data[i + 10 : i + 10 + 3 * count]
    if count == 0 or len(factors) < 3 * count:
        return None
    h = max(factors[3 * c + 1] >> 4 for c in range(count))
    v = max(factors[3 * c + 1] & 15 for c in range(count))
    if count == 1:  # a single component is never interleaved: 8 x 8 blocks
        h = v = 1
    return (8 * h, 8 * v) if h and v else None


#: sorts after every real step of :func:`_doubled_steps` (which lie within +-1020)
_DROPPED = np.int16(np.iinfo(np.int16).max)


def _median_of_doubled(doubled: np.ndarray, drop: np.ndarray | None = None) -> np.ndarray:
    """Median along axis 2 of ``doubled`` (L x J x M x C int16: twice the steps), halved, as
    float32; without the entries where ``drop`` (L x J x M) and NaN where fewer than half of
    the M remain. The steps are multiples of 1/2 level (means of two 8-bit rows), so sorting
    their doubles as integers is exact and gives the float median bit for bit, several times
    faster than ``np.median`` on floats (``np.nanmedian``: ~50x slower still)."""
    m = doubled.shape[2]
    if drop is None:
        ordered = np.sort(doubled, axis=2)
        lo, hi = ordered[:, :, (m - 1) // 2], ordered[:, :, m // 2]
        return (lo.astype(np.float32) + hi) * np.float32(0.25)
    ordered = np.sort(np.where(drop[..., None], _DROPPED, doubled), axis=2)
    count = (~drop).sum(axis=2)  # L x J
    lo = np.clip((count - 1) // 2, 0, m - 1)[:, :, None, None]
    hi = np.clip(count // 2, 0, m - 1)[:, :, None, None]
    shape = ordered.shape[:2] + (1,) + ordered.shape[3:]
    lo = np.take_along_axis(ordered, np.broadcast_to(lo, shape), axis=2)[:, :, 0]
    hi = np.take_along_axis(ordered, np.broadcast_to(hi, shape), axis=2)[:, :, 0]
    median = (lo.astype(np.float32) + hi) * np.float32(0.25)
    median[count * 2 < m] = np.nan
    return median


def _boundary_rows(image: np.ndarray, mcu: tuple[int, int], offset: int):
    """(steps array of NaN, the boundary indices measured, the 4 rows round each boundary as
    BGR uint8: 2 above, then 2 below, each block of ``len(index)`` rows); the last two None
    when no boundary can be measured."""
    mw, mh = mcu
    height, width = image.shape[:2]
    columns = width // mw
    bands = -(-height // mh)
    steps = np.full((bands + 1, columns, 3), np.nan, np.float32)
    rows = np.arange(1, bands) * mh + offset
    keep = (rows >= 2) & (rows + 2 <= height)
    rows, index = rows[keep], np.arange(1, bands)[keep]
    if len(rows) == 0 or columns == 0:
        return steps, None, None
    picked = np.ascontiguousarray(
        image[np.concatenate([rows - 2, rows - 1, rows, rows + 1]), : columns * mw]
    )
    return steps, index, picked


def _doubled_steps(picked: np.ndarray, n: int, mcu_width: int) -> np.ndarray:
    """Twice (mean of the 2 rows below) - (mean of the 2 rows above) per pixel column, in Y,
    Cb, Cr (int16, n x J x M x 3)."""
    ycc = cv2.cvtColor(picked, cv2.COLOR_BGR2YCrCb).astype(np.int16)
    doubled = (ycc[2 * n : 3 * n] + ycc[3 * n :]) - (ycc[:n] + ycc[n : 2 * n])
    return doubled.reshape(n, -1, mcu_width, 3)[..., [0, 2, 1]]


def _one_sided_clipping(picked: np.ndarray, n: int, mcu_width: int) -> np.ndarray:
    """Per pixel column (n x J x M), whether it is clipped (a channel at 0 or 255) on one side
    of the boundary only."""
    b, g, r = cv2.split(picked)
    clipped = (cv2.min(cv2.min(b, g), r) == 0) | (cv2.max(cv2.max(b, g), r) == 255)
    side_above = clipped[:n] | clipped[n : 2 * n]
    side_below = clipped[2 * n : 3 * n] | clipped[3 * n :]
    return (side_above != side_below).reshape(n, -1, mcu_width)


def boundary_steps(
    image: np.ndarray, mcu: tuple[int, int], offset: int = 0, skip_clipped: bool = False
) -> np.ndarray:
    """Per-column steps of an 8-bit BGR picture across the rows ``k * mcu_height + offset``
    (k >= 1), in Y, Cb, Cr.

    Returns ``(B + 1) x J x 3`` float32, ``B`` = MCU rows, ``J`` = whole MCU columns: entry
    ``[k, j]`` is the median over MCU column ``j``'s pixel columns of (mean of the 2 rows below
    the boundary) - (mean of the 2 rows above). With ``skip_clipped``, pixel columns that are
    clipped (a colour channel at 0 or 255) on one side of the boundary only do not count: an
    offset was cut off there, so the step is not the offset; an entry with fewer than half its
    columns left is NaN. Rows 0 and B (no boundary there, the picture's top and bottom) and
    boundaries too close to the edge are NaN.
    """
    plain, clipped = _both_steps(image, mcu, offset, skip_clipped)
    return plain if clipped is None else clipped


def _both_steps(image: np.ndarray, mcu: tuple[int, int], offset: int, skip_clipped: bool):
    """(:func:`boundary_steps` plain, the same with ``skip_clipped``, or None when that is
    the plain one because no column is clipped on one side only; not computed unless
    ``skip_clipped``)."""
    steps, index, picked = _boundary_rows(image, mcu, offset)
    if index is None:
        return steps, None
    n, mw = len(index), mcu[0]
    doubled = _doubled_steps(picked, n, mw)
    plain = steps.copy()
    plain[index] = _median_of_doubled(doubled)
    if not skip_clipped:
        return plain, None
    drop = _one_sided_clipping(picked, n, mw)
    if not drop.any():
        return plain, None
    steps[index] = _median_of_doubled(doubled, drop)
    return plain, steps


def _window(steps: np.ndarray, k: int, j: int) -> np.ndarray:
    """Staircase window (J x C) for MCU row ``k`` split at column ``j``: the steps of boundary
    ``k + 1`` left of ``j`` followed by those of boundary ``k`` from ``j`` on."""
    return np.concatenate([steps[k + 1, :j], steps[k, j:]])


def _best_staircase(steps: np.ndarray, min_offset: np.ndarray, spread: np.ndarray):
    """(row k, split j, offset C-vector, coherence, channel) of the strongest coherent
    staircase whose median step reaches ``min_offset`` (per channel) in some channel, or None.

    A staircase counts when, in that channel, at least MIN_COHERENCE of its steps agree with
    its median, at least half the picture's width was measurable, and (when both parts hold
    three steps or more) each part's median agrees on its own. Candidates are found first by
    counting, with cumulative sums, the steps beyond ``min_offset`` on either side of each
    split (a median that reaches it needs half the steps beyond it), so only a few windows are
    examined in full.
    """
    rows, columns, channels = steps.shape
    if rows < 2 or columns < 4:
        return None
    finite = np.isfinite(steps)
    counted = np.concatenate([np.zeros((rows, 1, channels)), np.cumsum(finite, axis=1)], 1)
    # number of measurable steps in each window: boundary k+1 left of j, boundary k from j
    n = counted[1:, :, :] + (counted[:-1, -1:, :] - counted[:-1, :, :])  # K x (J+1) x C
    best, best_value = None, 0.0
    for sign in (1.0, -1.0):
        with np.errstate(invalid="ignore"):
            beyond = np.nan_to_num(sign * steps) >= np.asarray(min_offset)[None, None, :]
        c = np.concatenate([np.zeros((rows, 1, channels)), np.cumsum(beyond, axis=1)], 1)
        hits = c[1:, :, :] + (c[:-1, -1:, :] - c[:-1, :, :])
        candidates = (hits * 2 >= n) & (n >= max(4, columns // 2)) & (hits > 0)
        for k, j, ch in zip(*np.nonzero(candidates)):
            window = _window(steps, int(k), int(j))
            values = window[:, ch]
            ok = np.isfinite(values)
            median = float(np.median(values[ok]))
            if sign * median < min_offset[ch] or abs(median) <= best_value:
                continue
            tolerance = max(1.0, 2.0 * spread[ch], 0.35 * abs(median))
            with np.errstate(invalid="ignore"):
                agree = np.abs(values - median) <= tolerance  # False where not measured
            coherence = float(np.mean(agree[ok]))
            one_sided = not (np.isfinite(values[:j]).any() and np.isfinite(values[j:]).any())
            if one_sided:  # damage from MCU row 0 offsets boundary 1 from its first column
                first = int(np.argmax(ok))
                if coherence < MIN_COHERENCE_ONE_SIDED or not agree[first]:
                    continue
            elif coherence < MIN_COHERENCE:
                # a large offset that both parts show, the other steps hidden by edges
                # (flat columns, steps near 0, are no edge and count against it)
                flat = float(np.mean(np.abs(values[ok]) <= tolerance))
                if not (
                    abs(median) >= STRONG_OFFSET
                    and coherence >= MIN_COHERENCE_STRONG
                    and flat <= MAX_FLAT_STRONG
                    and agree[:j].sum() >= MIN_PART_AGREEING
                    and agree[j:].sum() >= MIN_PART_AGREEING
                ):
                    continue
            parts_ok = True
            if coherence >= MIN_COHERENCE or one_sided:  # each part's median agrees on its own
                for part in (values[:j], values[j:]):
                    part = part[np.isfinite(part)]
                    if len(part) >= 3:
                        m = float(np.median(part))
                        parts_ok &= bool(
                            np.sign(m) == np.sign(median) and abs(m) >= 0.5 * abs(median)
                        )
            if parts_ok:
                best_value = abs(median)
                with np.errstate(all="ignore"):
                    offset = np.array(
                        [
                            float(np.median(w[np.isfinite(w)])) if np.isfinite(w).any() else 0.0
                            for w in window.T
                        ]
                    )
                best = (int(k), int(j), offset, coherence, int(ch))
    return best


def _spread(steps: np.ndarray) -> np.ndarray:
    """Per channel, the robust spread (1.4826 x MAD) of all the steps measured at one set of
    rows: how much the picture's own texture (and, on the grid, its blocking) varies from one
    MCU column's step to the next; a staircase's steps may vary by twice that."""
    values = steps.reshape(-1, steps.shape[-1])
    spread = np.zeros(values.shape[1])
    for c in range(values.shape[1]):
        v = values[np.isfinite(values[:, c]), c]
        if len(v):
            spread[c] = 1.4826 * float(np.median(np.abs(v - np.median(v))))
    return spread


def find_dc_desync(image: np.ndarray, mcu: tuple[int, int]) -> Desync | None:
    """The desynchronisation in a decoded 8-bit BGR JPEG picture, or None.

    The strongest coherent staircase on the MCU grid is compared with the strongest at rows
    :data:`CONTROL_OFFSETS` off the grid (the same picture's edges and texture, without any
    block structure): it must reach :data:`MIN_OFFSET` and :data:`CONTROL_MARGIN` times that,
    in the same channel. Steps are measured twice, over all columns and without the columns
    where the offset was clipped (a large offset on a dark or saturated picture is cut off at
    0 or 255, so the steps there vary); either may find it.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        return None
    plain, clipped = _both_steps(image, mcu, 0, skip_clipped=True)
    # without one-sided clipping the second pass's grid is the first's (its controls may differ)
    for grid, skip_clipped in ((plain, False), (plain if clipped is None else clipped, True)):
        found = _best_staircase(grid, np.full(3, MIN_OFFSET), _spread(grid))
        if found is None:
            continue
        k, j, offset, coherence, channel = found
        floor = np.full(3, np.inf)
        floor[channel] = abs(offset[channel]) / CONTROL_MARGIN
        if any(
            _best_staircase(control, floor, _spread(control)) is not None
            for control in (
                boundary_steps(image, mcu, shift, skip_clipped) for shift in CONTROL_OFFSETS
            )
        ):
            continue  # as strong a staircase off the grid: the picture's own structure
        others = grid.copy()
        others[k : k + 2] = np.nan
        if _best_staircase(others, floor, _spread(grid)) is not None:
            continue  # a second one on the grid: edges on the MCU grid (tiles, stripes)
        return Desync(
            row=k * mcu[1],
            column=j * mcu[0],
            offset=tuple(round(float(v), 2) for v in offset),
            coherence=coherence,
        )
    return None
