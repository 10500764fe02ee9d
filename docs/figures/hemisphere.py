"""Draw docs/figures/hemisphere.png: the directions selector.hemisphere aims for (count 30).

Run from the repository root: ``python docs/figures/hemisphere.py``. The points are the
selector's own :func:`hemisphere_directions` (Fibonacci spiral, equal solid angle each), so the
figure in docs/capture.md stays what the default pipeline asks of a capture.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from difftex.plugins.select.selector import hemisphere_directions

COUNT = 30  # pipelines/default.yaml: select.count
OUT = Path(__file__).with_suffix(".png")


def main() -> Path:
    d = hemisphere_directions(COUNT)
    tilt = np.degrees(np.arccos(np.clip(d[:, 2], -1, 1)))  # from straight above
    azimuth = np.arctan2(d[:, 1], d[:, 0])
    fig = Figure(figsize=(7.2, 3.4), dpi=90, layout="constrained")
    top = fig.add_subplot(1, 2, 1, projection="polar")
    top.scatter(azimuth, tilt, c=tilt, cmap="viridis", vmin=0, vmax=90, s=28)
    top.set_rlim(0, 90)
    top.set_rticks([30, 60, 90], labels=["30°", "60°", "90°"])
    top.set_xticks([])
    top.set_title(
        "seen from above: where the phone goes\n(distance from centre = tilt)", fontsize=9
    )
    side = fig.add_subplot(1, 2, 2)
    radius = np.hypot(d[:, 0], d[:, 1])
    side.scatter(
        np.where(d[:, 0] >= 0, radius, -radius),
        d[:, 2],
        c=tilt,
        cmap="viridis",
        vmin=0,
        vmax=90,
        s=28,
    )
    arc = np.linspace(0, math.pi, 91)
    side.plot(np.cos(arc), np.sin(arc), color="0.7", lw=0.8)
    for deg in (30, 60):
        t = math.radians(deg)
        side.plot([0, math.sin(t)], [0, math.cos(t)], color="0.8", lw=0.6, ls="--")
        side.text(1.02 * math.sin(t), 1.02 * math.cos(t), f"{deg}°", fontsize=7, color="0.4")
    side.fill_between([-0.35, 0.35], -0.06, 0, color="tab:brown", alpha=0.6)
    side.text(0, -0.16, "sample", ha="center", fontsize=8)
    side.set_aspect("equal")
    side.set_xlim(-1.15, 1.15)
    side.set_ylim(-0.25, 1.12)
    side.axis("off")
    side.set_title(
        f"from the side: {COUNT} directions, equal solid angle each,\nmost of them "
        f"tilted (half beyond 60°)",
        fontsize=9,
    )
    fig.savefig(OUT, format="png", metadata={"Software": None})
    return OUT


if __name__ == "__main__":
    print(main())
