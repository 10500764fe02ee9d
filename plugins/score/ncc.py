"""Scorer stage: how well each aligned frame agrees with the reference, and which to keep.

A homography can be wrong while looking plausible (a repeated texture matched one tile off, a
fit dominated by the background). The paper therefore warps each aligned frame onto the
reference, computes the normalised cross-correlation (NCC) of the two, and keeps only the best
20 % of frames whose NCC exceeds 0.75: the minimum compositor is unforgiving, one misaligned
frame darkens every edge.

NCC is computed on the grey (luma) image, over the pixels the warped frame covers only, so the
black outside a frame never counts as disagreement. Grey rather than per-channel because the
colour of highlights changes between views while the structure that alignment errors disturb
is the same in every channel; a third of the work too.

Glare (``glare_mask``): a flash glare is an additive, smooth, often saturating blob
that sits at a different place in every frame. It dominates the grey variance of a glossy
sample, so two perfectly aligned frames with their glare in different places correlate poorly
(the synthetic glossy book of tests/glare_book.py: NCC 0.66 and 0.55 for frames with their true
homographies), and the frame that would remove the reference's glare -- typically one from the
side that sees the cover only partly -- is the one dropped. With ``glare_mask`` NCC skips the
pixels where either image shows glare:
near saturation in either, or where the low-passed log ratio of the two departs from its robust
centre by more than ``glare_k`` robust sd (:func:`glare_free`). Exposure is a constant log ratio
and texture cancels in it once both are aligned; a misalignment makes the ratio noisy
everywhere, which widens the robust sd, so it masks little and the frame is still refused (the
book shifted 8 px across its print: 0.43 with the mask, 0.23 without; along the print 0.75,
borderline; aligned frames 0.993). NCC stays a statistic of the overlap only, so a frame
seeing 60 % of the reference is judged on that 60 %.

Reference functions: :func:`masked_ncc`, :func:`glare_free`, :func:`score_frames`,
:func:`choose_frames`; :func:`difftex.plugins.geometry.warp_to_reference` does the warping.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from difftex.artifacts import Alignment, Scores
from difftex.capture import Capture
from difftex.errors import FrameError, StageError
from difftex.geometry import resize_transform, warp_to_reference
from difftex.imaging import as_grey
from difftex.parallel import opencv_single_threaded
from difftex.params import Param, StageConfig
from difftex.stage import Stage

#: fewer valid pixels than this fraction of the reference: the overlap is too small to judge
MIN_OVERLAP = 0.05
#: whether NCC leaves glare out by default (measured on the quick suite, docs/plugins.md)
GLARE_MASK_DEFAULT = True


def masked_ncc(a: np.ndarray, b: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Zero-mean normalised cross-correlation of ``a`` and ``b`` over the pixels where ``valid``.

    ``a``, ``b``: arrays of one shape (H x W grey or H x W x C, where channels are pooled);
    ``valid``: bool H x W (None: every pixel). Returns a value in [-1, 1], or NaN when fewer than
    two pixels are valid or either image is constant there (NCC is undefined).
    """
    a, b = np.asarray(a), np.asarray(b)
    if valid is not None:  # select first, then widen: the same float64 values, less to convert
        valid = np.asarray(valid, dtype=bool)
        a, b = a[valid], b[valid]
    x = a.astype(np.float64, copy=False).ravel()
    y = b.astype(np.float64, copy=False).ravel()
    if x.size < 2:
        return float("nan")
    x = x - x.mean()
    y = y - y.mean()
    # numpy's own pairwise sums, not np.dot: OpenBLAS splits a dot over the threads it finds
    # idle, so under load the same call sums in another order (last-bit differences that make
    # a score, and a tie in the ranking, depend on the machine's load)
    denom = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
    if denom <= 1e-12:
        return float("nan")
    return float(np.clip((x * y).sum() / denom, -1.0, 1.0))


@dataclass(frozen=True)
class GlareRule:
    """How :func:`glare_free` finds glare: ``saturation`` (grey, encoded [0, 1]) and above is
    glare in either image; ``k`` robust sd and at least ``floor`` of low-passed (``sigma`` px)
    log ratio away from its median is glare in one of them; the mask grows by ``grow`` px; if
    less than ``min_kept`` of the overlap is left, NCC is taken unmasked."""

    saturation: float = 0.92
    k: float = 3.0
    floor: float = 0.05
    sigma: float = 3.0
    grow: int = 3
    min_kept: float = 0.25


def _normalised_blur(image: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    blurred = cv2.GaussianBlur(np.where(valid, image, 0).astype(np.float32), (0, 0), sigma)
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    return blurred / np.maximum(weight, 1e-6)


def glare_free(a: np.ndarray, b: np.ndarray, valid: np.ndarray, rule: GlareRule) -> np.ndarray:
    """Reference function: the pixels of ``valid`` where neither grey image ``a`` nor ``b``
    (aligned, encoded [0, 1]) shows glare under ``rule`` (see the module docstring).

    Log ratio of the low-passed images rather than a difference: an exposure change is then a
    constant, not a texture-shaped residual. The +0.02 keeps dark pixels from dominating it.
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.sum() < 2:
        return valid
    ratio = np.log(_normalised_blur(a, valid, rule.sigma) + 0.02) - np.log(
        _normalised_blur(b, valid, rule.sigma) + 0.02
    )
    centre = float(np.median(ratio[valid]))
    spread = 1.4826 * float(np.median(np.abs(ratio[valid] - centre)))
    glare = (
        (np.abs(ratio - centre) > max(rule.k * spread, rule.floor))
        | (a >= rule.saturation)
        | (b >= rule.saturation)
    )
    if rule.grow > 0:
        kernel = np.ones((2 * rule.grow + 1, 2 * rule.grow + 1), np.uint8)
        glare = cv2.dilate(glare.astype(np.uint8), kernel).astype(bool)
    return valid & ~glare


class ReferenceGrid:
    """The reference prepared once for scoring: its grey image at the working size, and the map
    from full-resolution reference pixels to working pixels."""

    def __init__(
        self, reference: np.ndarray, working_size: int | None = None, glare: GlareRule | None = None
    ):
        self.glare = glare
        #: per scored frame, the fraction of its overlap left out as glare (with ``glare``)
        self.masked: list[float] = []
        grey = as_grey(reference)
        height, width = grey.shape
        size = (width, height)
        if working_size is not None and max(width, height) > working_size:
            s = working_size / max(width, height)
            size = (max(1, round(width * s)), max(1, round(height * s)))
            grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        self.grey = grey
        self.size = size
        self.to_work = resize_transform((width, height), size)

    def score(self, image: np.ndarray, H) -> tuple[float, float]:
        """(ncc, overlap) of ``image`` (BGR float, full resolution) warped by ``H``."""
        value, cover, masked = self.score_one(image, H)
        if masked is not None:
            self.masked.append(masked)
        return value, cover

    def score_one(self, image: np.ndarray, H) -> tuple[float, float, float | None]:
        """(ncc, overlap, glare-masked fraction or None) of ``image`` warped by ``H``; keeps
        no state, so frames can be scored from several threads at once."""
        grey = as_grey(image)
        frame_size = grey.shape[1::-1]
        if frame_size != self.size:
            grey = cv2.resize(grey, self.size, interpolation=cv2.INTER_AREA)
        warped, judged, cover, masked = self.prepare(grey, frame_size, H)
        return masked_ncc(warped, self.grey, judged), cover, masked

    def prepare(self, grey: np.ndarray, frame_size: tuple[int, int], H):
        """``(warped, judged pixels, overlap, glare-masked fraction or None)`` of a frame of
        ``frame_size`` (width, height) already reduced to this grid's size (``grey``: float32,
        as :meth:`Capture.grey_thumbnail` gives it): all of :meth:`score_one` but the NCC."""
        if tuple(frame_size) != self.size:
            frame_to_work = resize_transform(tuple(frame_size), self.size)
        else:
            frame_to_work = np.eye(3)
        Hw = self.to_work @ np.asarray(H, dtype=np.float64) @ np.linalg.inv(frame_to_work)
        warped, valid = warp_to_reference(grey, Hw, self.size)
        judged, masked = valid, None
        if self.glare is not None:
            free = glare_free(warped, self.grey, valid, self.glare)
            enough = free.sum() >= self.glare.min_kept * max(1, valid.sum())
            judged = free if enough else valid
            masked = 1.0 - float(judged.sum()) / max(1, int(valid.sum()))
        return warped, judged, float(valid.mean()), masked


def score_frames(
    reference: np.ndarray,
    frames: dict[int, np.ndarray],
    homographies: dict[int, np.ndarray],
    working_size: int | None = None,
    glare: GlareRule | None = None,
) -> dict[int, tuple[float, float]]:
    """Reference function: ``{index: (ncc, overlap)}`` for frames (BGR float) warped onto
    ``reference`` by their homographies; ``overlap`` is the valid fraction of the reference.

    With ``working_size`` the images are first reduced (``INTER_AREA``) so their long side is at
    most that, and each homography conjugated to match: NCC is a statistic over many pixels and
    changes little, while the warp becomes several times cheaper. With ``glare`` NCC skips the
    pixels :func:`glare_free` marks as glare (the overlap is still the whole covered fraction).
    """
    grid = ReferenceGrid(reference, working_size, glare)
    return {i: grid.score(image, homographies[i]) for i, image in frames.items()}


def choose_frames(
    ncc: dict[int, float], reference: int, fraction: float, threshold: float, min_frames: int
) -> tuple[list[int], dict[int, str]]:
    """Reference function of the keep/drop rule: ``(kept, dropped reasons)``.

    Candidates are the non-reference frames; those with NCC above ``threshold`` pass. Of the
    candidates, the best ``fraction * n_candidates`` (rounded half up; at least ``min_frames``)
    are kept if they pass; ``min_frames`` only matters when the fraction rounds to fewer. Ties
    in NCC are broken by frame index. The reference is always kept.
    """
    candidates = [i for i in ncc if i != reference]
    ranked = sorted(candidates, key=lambda i: (-_finite(ncc[i]), i))
    n_best = max(math.floor(fraction * len(candidates) + 0.5), min_frames)
    kept = [reference]
    dropped: dict[int, str] = {}
    for rank, i in enumerate(ranked):
        value = ncc[i]
        if not np.isfinite(value):
            dropped[i] = "ncc undefined (no overlap or no contrast)"
        elif value <= threshold:
            dropped[i] = f"ncc {value:.2f} below threshold {threshold:g}"
        elif rank >= n_best:
            dropped[i] = f"ncc {value:.2f} not in the best {fraction * 100:g}%"
        else:
            kept.append(i)
    return sorted(kept), dropped


def _finite(value: float) -> float:
    return value if np.isfinite(value) else -np.inf


@dataclass(frozen=True)
class ScorerConfig(StageConfig):
    """``scorer.ncc``'s parameters, typed (see :attr:`NccScorer.params`)."""

    fraction: float
    threshold: float
    min_frames: int
    working_size: int | None
    min_overlap: float
    glare_mask: bool
    glare_k: float
    saturation: float

    def glare_rule(self) -> GlareRule | None:
        """The glare rule NCC uses, None without ``glare_mask``."""
        return GlareRule(saturation=self.saturation, k=self.glare_k) if self.glare_mask else None


def score_aligned(
    capture: Capture,
    alignment: Alignment,
    frames,
    config: ScorerConfig,
    threads: int | None = None,
    progress=iter,
):
    """(ncc, overlap, dropped, glare-masked fraction) of ``frames`` (aligned indices, the
    reference excluded) scored against the reference on ``threads`` threads (None: one per CPU
    core; ``progress`` wraps the iterator of results): NCC where defined, the covered fraction
    of the reference, the reasons of frames that cannot be read, cover too little or have no
    defined NCC, and (with ``glare_mask``) the fraction of each overlap left out as glare."""
    ref = capture.reference
    grid = ReferenceGrid(capture.load(ref), config.working_size, config.glare_rule())
    ncc: dict[int, float] = {ref: 1.0}
    overlap: dict[int, float] = {ref: 1.0}
    masked: dict[int, float] = {}
    dropped: dict[int, str] = {}

    def one(i: int):
        try:  # the thumbnail the matcher kept, if it is the grid's size (else decoded here)
            grey = capture.grey_thumbnail(i, grid.size)
        except FrameError as exc:
            capture.unusable[i] = exc.message
            return i, exc.message, None
        return (
            i,
            None,
            grid.prepare(grey, (capture.width, capture.height), alignment.homographies[i]),
        )

    def _record(i: int, value: float, cover: float, glare: float | None) -> None:
        overlap[i] = round(cover, 4)
        if glare is not None:
            masked[i] = round(glare, 4)
        if cover < config.min_overlap:
            dropped[i] = (
                f"overlap {cover:.2f} of the reference below min_overlap {config.min_overlap:g}"
            )
        if np.isfinite(value):
            ncc[i] = value
        elif i not in dropped:
            dropped[i] = "ncc undefined (no overlap or no contrast)"

    # warps and glare masks on a thread pool (OpenCV releases the GIL), in order; the NCC
    # after it (1.5 MB a frame held); OpenCV's pool off inside: the same bits every run
    workers = max(1, min(threads or os.cpu_count() or 1, 8))
    with opencv_single_threaded(), ThreadPoolExecutor(max_workers=workers) as pool:
        prepared = list(progress(pool.map(one, frames)))
    for i, why, result in prepared:
        if result is None:
            dropped[i] = f"cannot load frame: {why}"
            continue
        warped, judged, cover, glare = result
        _record(i, masked_ncc(warped, grid.grey, judged), cover, glare)
    return ncc, overlap, dropped, masked


def none_passed(
    stage_id: str, capture: Capture, judged: dict[int, float], candidates: int, threshold: float
) -> StageError:
    """The error when every aligned frame fails the threshold: the best NCC and a threshold
    that would let it pass."""
    best = max((v for i, v in judged.items() if i != capture.reference), default=None)
    best_text = f"best {best:.3f}" if best is not None else "none could be scored"
    relaxed = max(-1.0, round((best if best is not None else threshold) - 0.05, 2))
    return StageError(
        f"all {candidates} aligned frames were rejected: none has NCC above "
        f"{threshold:g} ({best_text})",
        path=capture.yaml_path,
        fix=f"relax the threshold, e.g. --set {stage_id}.threshold={relaxed:g}"
        f", or check the alignment",
    )


class NccScorer(Stage):
    """Warp each aligned frame onto the reference, score it by NCC, keep the best ones.

    Scores only the frames the alignment kept; ``Scores.dropped`` holds the scorer's own
    reasons (frames the matcher dropped keep theirs in ``Alignment.dropped``). ``fraction``
    is of the scored non-reference frames, rounded; the reference is kept on top of it.
    """

    name = "scorer.ncc"
    summary = "NCC of each aligned frame against the reference; keep the best 20% above 0.75"
    inputs = {"capture": Capture, "alignment": Alignment}
    outputs = {"scores": Scores}
    params = (
        Param(
            "fraction",
            "float",
            0.2,
            "keep this best fraction of the aligned frames",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "threshold",
            "float",
            0.75,
            "drop frames whose NCC is not above this",
            minimum=-1.0,
            maximum=1.0,
        ),
        Param(
            "min_frames",
            "int",
            3,
            "keep at least this many passing frames when the fraction rounds to fewer",
            minimum=0,
            maximum=100_000,
        ),
        Param(
            "working_size",
            "int",
            640,
            "long side in pixels of the images NCC is computed on (null: full resolution)",
            minimum=32,
            maximum=65536,
            nullable=True,
        ),
        Param(
            "min_overlap",
            "float",
            MIN_OVERLAP,
            "frames covering less than this fraction of the reference are dropped",
            minimum=0.0,
            maximum=1.0,
        ),
        Param(
            "glare_mask",
            "bool",
            GLARE_MASK_DEFAULT,
            "leave glare (near saturation, or far brighter than the other image) out of NCC",
        ),
        Param(
            "glare_k",
            "float",
            3.0,
            "glare: low-passed log ratio this many robust sd from its median",
            minimum=1.0,
            maximum=100.0,
        ),
        Param(
            "saturation",
            "float",
            0.92,
            "glare: grey values (0..1) at or above this",
            minimum=0.5,
            maximum=1.0,
        ),
    )

    def run(self, ctx, capture: Capture, alignment: Alignment):
        config = ScorerConfig.from_params(ctx.params)
        ref = capture.reference
        todo = [i for i in alignment.aligned if i != ref]
        ncc, overlap, dropped, masked = score_aligned(
            capture,
            alignment,
            todo,
            config,
            progress=lambda results: ctx.progress(
                results, total=len(todo), desc=f"{ctx.stage_id}: scoring"
            ),
        )
        judged = {i: v for i, v in ncc.items() if i not in dropped}
        kept, reasons = choose_frames(
            judged, ref, config.fraction, config.threshold, config.min_frames
        )
        dropped.update(reasons)
        passing = [i for i, v in judged.items() if i != ref and v > config.threshold]
        ctx.record.update(
            candidates=len(todo),
            passing=len(passing),
            kept=kept,
            ncc={str(i): round(v, 4) for i, v in sorted(ncc.items())},
        )
        if config.glare_mask:
            ctx.record["glare_masked"] = {str(i): v for i, v in sorted(masked.items())}
        if todo and not passing:
            raise none_passed(ctx.stage_id, capture, judged, len(todo), config.threshold)
        info = {
            "overlap": {str(k): v for k, v in sorted(overlap.items())},
            "fraction": config.fraction,
            "threshold": config.threshold,
        }
        scores = Scores(
            ncc={i: float(v) for i, v in ncc.items()}, kept=kept, dropped=dropped, info=info
        )
        return {"scores": scores}
