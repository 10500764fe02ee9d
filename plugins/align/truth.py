"""The ``matcher.truth`` stage: the capture's ground-truth homographies as the alignment.

A simulated capture (and any capture with a ``ground_truth/truth.yaml`` beside capture.yaml)
lists, per frame, the exact ``homography`` that maps the frame's pixels onto the reference's
(the sample's plane, z = 0). This stage returns those for the selected frames, untouched.

Why it exists: it is the reference row "the true-homography minimum" (``pipelines/oracle.yaml``):
what the rest of a pipeline reaches when alignment is perfect, so a bench table shows how much
of a method's error is alignment and how much is everything else. It is not a method: a real
capture has no truth, and then the stage refuses with a clear error.
"""

from __future__ import annotations

import numpy as np

from difftex.artifacts import Alignment, Selection
from difftex.capture import TRUTH_FILE, Capture
from difftex.errors import StageError
from difftex.stage import Stage


class TruthMatcher(Stage):
    """``matcher.truth``: see the module doc (numpy; reading the truth is the reference)."""

    name = "matcher.truth"
    summary = "the ground-truth homographies of a simulated capture (a reference row, not a method)"
    inputs = {"capture": Capture, "selection": Selection}
    outputs = {"alignment": Alignment}
    params = ()
    version = "1"

    def run(self, ctx, capture, selection):
        path = capture.root / TRUTH_FILE
        truth = capture.truth
        if truth is None or not truth.homographies:
            what = "has no frames with homographies" if truth is not None else "does not exist"
            raise StageError(
                f"{ctx.stage_id}: matcher.truth needs the capture's ground truth, and "
                f"{TRUTH_FILE} {what}",
                path,
                fix="use it on simulated captures only (difftex simulate); for real photos "
                "use matcher.sift",
            )
        homographies: dict[int, np.ndarray] = {}
        dropped: dict[int, str] = {}
        info: dict[int, dict] = {}
        ref = capture.reference
        for i in dict.fromkeys([ref, *(int(i) for i in selection.indices)]):
            H = truth.homographies[i] if i < len(truth.homographies) else None
            if i in capture.unusable:
                dropped[i] = capture.unusable[i]
            elif H is None:
                dropped[i] = f"{TRUTH_FILE} gives frame {i} no homography"
            else:
                homographies[i] = np.array(H, dtype=np.float64)
                info[i] = {"source": "truth", "reference": i == ref}
        if ref not in homographies:
            raise StageError(
                f"{ctx.stage_id}: {TRUTH_FILE} gives the reference frame {ref} no homography",
                path,
                fix="regenerate the ground truth",
            )
        ctx.record.update(
            reference=ref,
            aligned=len(homographies),
            dropped=len(dropped),
            source=str(TRUTH_FILE),
        )
        return {"alignment": Alignment(homographies=homographies, dropped=dropped, info=info)}
