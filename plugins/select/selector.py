"""Selector stages: which frames to align.

A capture holds many more frames than the compositor needs; what matters for removing highlights
is that the chosen frames saw the sample from directions spread over the hemisphere, so that each
surface point is free of the specular lobe in some of them. ``selector.hemisphere`` (the paper's)
picks frames by their IMU orientation; ``selector.all`` takes every usable frame.

Camera directions (surface -> camera) are ``R(q) @ [0, 0, 1]`` for the device -> world quaternion
``q`` (see :func:`difftex.plugins.geometry.camera_direction`); world z is up, so a sample lying
flat has the upper hemisphere ``z >= 0`` above it.

Reference function: :func:`select_by_direction`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from difftex import run_warnings
from difftex.artifacts import Selection
from difftex.capture import Capture
from difftex.geometry import angle_deg, camera_direction
from difftex.params import Param, StageConfig
from difftex.stage import Stage

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def hemisphere_directions(
    count: int, method: str = "fibonacci", rng: np.random.Generator | None = None
) -> np.ndarray:
    """``count`` unit vectors spread uniformly (by solid angle) over the hemisphere z > 0.

    ``fibonacci``: the deterministic Fibonacci spiral: heights ``z_k = 1 - (k + 0.5) / count``
    (equal-area bands, since a sphere's area is uniform in z) turned by the golden angle each step;
    ordered from the zenith down. ``stratified``: one random point in each equal-area band
    (``z_k = 1 - (k + u_k) / count``, azimuth uniform), drawn from ``rng`` (seeded by the stage).
    """
    k = np.arange(count, dtype=np.float64)
    if method == "fibonacci":
        z = 1.0 - (k + 0.5) / count
        phi = k * GOLDEN_ANGLE
    elif method == "stratified":
        rng = rng if rng is not None else np.random.default_rng(0)
        z = 1.0 - (k + rng.random(count)) / count
        phi = rng.random(count) * 2 * math.pi
    else:
        raise ValueError(f"unknown direction sampling {method!r}")
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def rotation_to_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation taking world z to the unit vector ``axis`` (identity when axis is z)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis)
    c = float(np.dot(z, axis))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def select_by_direction(
    frame_dirs: dict[int, np.ndarray], targets: np.ndarray, count: int, reference: int | None = None
) -> list[int]:
    """Greedy nearest-direction selection (reference function of ``selector.hemisphere``).

    ``frame_dirs``: frame index -> unit camera direction; ``targets``: (K, 3) sample directions
    in the order they are served. The reference (if given and in ``frame_dirs``) is taken first
    and stands in for the target nearest to it; then each remaining target, in order, takes the
    not-yet-taken frame whose direction is closest (ties: lowest index), until ``count`` frames
    are taken or frames run out. Returns the indices in the order taken.
    """
    indices = sorted(frame_dirs)
    if not indices or count <= 0:
        return []
    dirs = np.array([frame_dirs[i] for i in indices], dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    taken: list[int] = []
    free = np.ones(len(indices), dtype=bool)
    open_targets = list(range(len(targets)))
    if reference is not None and reference in frame_dirs:
        row = indices.index(reference)
        free[row] = False
        taken.append(reference)
        if open_targets:
            nearest = int(np.argmax(targets @ dirs[row]))
            open_targets.remove(nearest)
    for t in open_targets:
        if len(taken) >= count or not free.any():
            break
        cos = np.where(free, dirs @ targets[t], -np.inf)
        row = int(np.argmax(cos))  # first maximum: lowest index on ties
        free[row] = False
        taken.append(indices[row])
    return taken


def evenly_spaced(indices: list[int], count: int) -> list[int]:
    """``count`` of ``indices`` spread evenly in capture order (first and last included)."""
    if count >= len(indices):
        return list(indices)
    if count <= 0:
        return []
    if count == 1:
        return [indices[0]]
    picks = np.round(np.linspace(0, len(indices) - 1, count)).astype(int)
    return [indices[i] for i in dict.fromkeys(picks.tolist())]


def _spread(dirs: list[np.ndarray], axis: np.ndarray) -> dict:
    """How widely a set of camera directions is spread: polar angles from ``axis``, the largest
    pairwise angle, and the mean angle to the set's nearest other member."""
    if not dirs:
        return {}
    d = np.array(dirs)
    polar = [angle_deg(v, axis) for v in d]
    cos = np.clip(d @ d.T, -1.0, 1.0)
    pair = np.degrees(np.arccos(cos))
    np.fill_diagonal(pair, np.inf)
    nearest = pair.min(axis=1) if len(d) > 1 else np.array([0.0])
    np.fill_diagonal(pair, 0.0)
    return {
        "polar_min_deg": round(float(min(polar)), 2),
        "polar_max_deg": round(float(max(polar)), 2),
        "polar_mean_deg": round(float(np.mean(polar)), 2),
        "max_pairwise_deg": round(float(pair.max()), 2),
        "mean_nearest_neighbour_deg": round(float(np.mean(nearest)), 2),
    }


@dataclass(frozen=True)
class SelectorConfig(StageConfig):
    """``selector.hemisphere``'s parameters, typed (see :attr:`HemisphereSelector.params`)."""

    count: int
    sampling: str
    axis: str


def select_in_order(usable: list[int], ref: int, count: int, info: dict) -> list[int]:
    """The fallback without orientations: ``count`` frames evenly spaced in capture order, the
    reference among them; ``info`` gains why and the order."""
    chosen = evenly_spaced(usable, count)
    if ref not in chosen:
        chosen = evenly_spaced([i for i in usable if i != ref], count - 1) + [ref]
    info["fallback"] = (
        "evenly spaced in capture order: fewer than two usable frames carry an orientation"
    )
    info["order"] = sorted(chosen)
    return chosen


def select_oriented(
    oriented: dict[int, np.ndarray],
    unoriented: list[int],
    ref: int,
    config: SelectorConfig,
    rng,
    info: dict,
) -> list[int]:
    """Frames by direction (:func:`select_by_direction` towards :func:`hemisphere_directions`
    about the configured pole), the reference first, topped up with unoriented frames evenly
    spaced in capture order; ``info`` gains the targets, the order, the fallback, the chosen
    directions and their spread."""
    count = config.count
    axis = np.array([0.0, 0.0, 1.0])
    if config.axis == "reference" and ref in oriented:
        axis = oriented[ref]
    n_targets = count if ref in oriented else count - 1
    targets = hemisphere_directions(max(n_targets, 0), config.sampling, rng)
    targets = targets @ rotation_to_axis(axis).T
    chosen = select_by_direction(oriented, targets, count, ref)
    info["order"] = list(chosen)
    info["targets"] = np.round(targets, 4).tolist()
    info["axis"] = np.round(axis, 4).tolist()
    if ref not in chosen:
        chosen = [ref] + chosen[: count - 1]
    fill = count - len(chosen)
    if fill > 0 and unoriented:
        extra = evenly_spaced([i for i in unoriented if i not in chosen], fill)
        chosen += extra
        info["fallback"] = (
            f"{len(extra)} frames without orientation added, evenly "
            f"spaced in capture order, to reach count"
        )
    elif unoriented:
        info["fallback"] = f"{len(unoriented)} frames without orientation ignored"
    else:
        info["fallback"] = None
    info["directions"] = {
        str(i): np.round(oriented[i], 4).tolist() for i in sorted(chosen) if i in oriented
    }
    info["spread"] = _spread([oriented[i] for i in chosen if i in oriented], axis)
    return chosen


class HemisphereSelector(Stage):
    """Frames whose camera directions cover the hemisphere evenly (the paper's selection).

    ``count`` target directions are sampled uniformly over the hemisphere (see
    :func:`hemisphere_directions`); each takes the closest frame not yet taken
    (:func:`select_by_direction`); the reference is always kept and stands in for its own target.
    Frames in ``capture.unusable`` are never chosen.

    Frames without orientation: if fewer than two usable frames carry one, the selection falls
    back to ``count`` frames evenly spaced in capture order (the reference added). If some do and
    some do not, the oriented frames are chosen by direction and, if they are fewer than
    ``count``, the rest is filled with unoriented frames evenly spaced in capture order.
    """

    name = "selector.hemisphere"
    summary = "frames whose IMU directions cover the hemisphere evenly (the paper's selection)"
    inputs = {"capture": Capture}
    outputs = {"selection": Selection}
    params = (
        Param(
            "count",
            "int",
            30,
            "frames to select, the reference included",
            minimum=1,
            maximum=100_000,
        ),
        Param(
            "sampling",
            "str",
            "fibonacci",
            "target directions: fibonacci (deterministic spiral) or stratified (seeded random, "
            "one per equal-area band)",
            choices=("fibonacci", "stratified"),
        ),
        Param(
            "axis",
            "str",
            "world_z",
            "hemisphere pole: world_z (sample lying flat) or reference (the reference camera's "
            "direction, for a sample that is not horizontal)",
            choices=("world_z", "reference"),
        ),
    )

    def run(self, ctx, capture: Capture):
        config = SelectorConfig.from_params(ctx.params)
        ref = capture.reference
        usable = [i for i in capture.usable]
        if ref not in usable:
            usable = sorted(set(usable) | {ref})
        oriented = {
            i: camera_direction(capture.frames[i].orientation)
            for i in usable
            if capture.frames[i].orientation is not None
        }
        unoriented = [i for i in usable if i not in oriented]
        info: dict = {
            "usable": len(usable),
            "without_orientation": len(unoriented),
            "count": config.count,
            "sampling": config.sampling,
        }
        if len(oriented) < 2:
            chosen = select_in_order(usable, ref, config.count, info)
            ctx.warn(
                f"{len(oriented)} of {len(usable)} usable frames carry an IMU orientation: "
                f"frames chosen evenly spaced in capture order, not by direction",
                code=run_warnings.NO_IMU,
            )
        else:
            chosen = select_oriented(oriented, unoriented, ref, config, ctx.rng, info)
        indices = sorted(set(chosen))
        ctx.record.update({k: v for k, v in info.items() if k not in ("targets", "directions")})
        ctx.record["selected"] = indices
        return {"selection": Selection(indices=indices, info=info)}


class AllFramesSelector(Stage):
    """Every usable frame (small captures, or when the orientation data is not trusted)."""

    name = "selector.all"
    summary = "every usable frame"
    inputs = {"capture": Capture}
    outputs = {"selection": Selection}
    params = ()

    def run(self, ctx, capture: Capture):
        indices = sorted(set(capture.usable) | {capture.reference})
        skipped = {str(i): why for i, why in capture.unusable.items()}
        ctx.record.update(selected=len(indices), skipped_unusable=skipped)
        return {"selection": Selection(indices=indices, info={"skipped_unusable": skipped})}
