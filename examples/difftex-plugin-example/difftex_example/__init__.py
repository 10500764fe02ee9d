"""An example third-party difftex stage.

``selector.every_nth`` takes every n-th usable frame in capture order (plus the reference):
what you want for a video sweep, where neighbouring frames are nearly identical.
"""

from difftex.artifacts import Selection
from difftex.capture import Capture
from difftex.params import Param
from difftex.stage import Stage


class EveryNthSelector(Stage):
    name = "selector.every_nth"
    summary = "every n-th usable frame in capture order, plus the reference"
    inputs = {"capture": Capture}
    outputs = {"selection": Selection}
    params = (
        Param("step", "int", 2, "take one frame in every `step`", minimum=1),
        Param("offset", "int", 0, "index of the first frame taken", minimum=0),
    )

    def run(self, ctx, capture):
        step, offset = ctx.params["step"], ctx.params["offset"]
        usable = capture.usable
        chosen = sorted({capture.reference} | set(usable[offset::step]))
        ctx.record["taken"] = len(chosen)
        return {"selection": Selection(chosen, info={"step": step})}
