"""``difftex bench --compare OLD [NEW]``: what got better or worse between two results files.

Runs are matched by (scene, pipeline, frames). For every metric both have, the change counts
when it exceeds ``threshold`` relative to the old value *and* ``min_abs`` in absolute terms (so
an MSE going from 0.010 to 0.012 is not news); its sign is judged by the metric's direction
(MSE lower is better, SSIM higher is better). Seconds and peak memory are compared only on
request, with their own (looser) threshold, since they depend on the machine's load.
"""

from __future__ import annotations

from .results import METRIC_DIRECTION, RESOURCE_DIRECTION
from .summary import fmt

DEFAULT_THRESHOLD = 0.05
DEFAULT_MIN_ABS = 0.01
DEFAULT_RESOURCE_THRESHOLD = 0.25


def _key(row: dict) -> tuple:
    return (row["scene"], row["pipeline"], row.get("frames"))


def _label(key: tuple) -> str:
    scene, pipeline, frames = key
    return f"{scene} x {pipeline}" + (f" @{frames}" if frames is not None else "")


def _judge(old, new, direction: int, threshold: float, min_abs: float):
    """(verdict, relative change) with verdict 'better', 'worse' or None."""
    if old is None or new is None or direction == 0:
        return None, None
    diff = float(new) - float(old)
    relative = diff / abs(old) if old else (float("inf") if diff else 0.0)
    if abs(diff) < min_abs or abs(relative) < threshold:
        return None, relative
    return ("better" if diff * direction > 0 else "worse"), relative


def compare_results(
    old: dict,
    new: dict,
    *,
    threshold: float = DEFAULT_THRESHOLD,
    min_abs: float = DEFAULT_MIN_ABS,
    resources: bool = False,
    resource_threshold: float = DEFAULT_RESOURCE_THRESHOLD,
) -> dict:
    """Changes from ``old`` to ``new`` (results dicts): better, worse, unchanged count, runs
    only in one of them, and status changes (a run that now fails is worse)."""
    old_rows = {_key(r): r for r in old["runs"]}
    new_rows = {_key(r): r for r in new["runs"]}
    changes: list[dict] = []
    unchanged = 0
    for key in [k for k in new_rows if k in old_rows]:
        a, b = old_rows[key], new_rows[key]
        if a["status"] != b["status"]:
            verdict = "better" if b["status"] == "ok" else "worse" if a["status"] == "ok" else None
            changes.append(
                {
                    "run": _label(key),
                    "metric": "status",
                    "old": a["status"],
                    "new": b["status"],
                    "relative": None,
                    "verdict": verdict or "worse",
                }
            )
            continue
        if b["status"] != "ok":
            continue
        pairs = [
            (
                m,
                a["metrics"].get(m),
                b["metrics"].get(m),
                METRIC_DIRECTION.get(m, 0),
                threshold,
                min_abs,
            )
            for m in b["metrics"]
            if m in a["metrics"]
        ]
        if resources:
            pairs += [
                (m, a.get(m), b.get(m), d, resource_threshold, min_abs)
                for m, d in RESOURCE_DIRECTION.items()
            ]
        for metric, x, y, direction, thr, floor in pairs:
            verdict, relative = _judge(x, y, direction, thr, floor)
            if verdict is None:
                unchanged += direction != 0 and x is not None and y is not None
                continue
            changes.append(
                {
                    "run": _label(key),
                    "metric": metric,
                    "old": x,
                    "new": y,
                    "relative": relative,
                    "verdict": verdict,
                }
            )
    return {
        "threshold": threshold,
        "min_abs": min_abs,
        "better": [c for c in changes if c["verdict"] == "better"],
        "worse": [c for c in changes if c["verdict"] == "worse"],
        "unchanged": int(unchanged),
        "only_old": [_label(k) for k in old_rows if k not in new_rows],
        "only_new": [_label(k) for k in new_rows if k not in old_rows],
    }


def format_comparison(cmp: dict, old_name: str = "old", new_name: str = "new") -> list[str]:
    """Plain text lines for the terminal."""

    def line(c):
        rel = "" if c["relative"] is None else f" ({c['relative'] * 100:+.1f} %)"
        old = c["old"] if isinstance(c["old"], str) else fmt(c["old"], c["metric"])
        new = c["new"] if isinstance(c["new"], str) else fmt(c["new"], c["metric"])
        return f"  {c['run']}: {c['metric']} {old} -> {new}{rel}"

    out = [
        f"compare {old_name} -> {new_name} (threshold {cmp['threshold'] * 100:g} %, "
        f"at least {cmp['min_abs']:g} absolute)"
    ]
    for what in ("worse", "better"):
        out.append(f"{what}: {len(cmp[what])}")
        out += [line(c) for c in cmp[what]]
    out.append(f"unchanged: {cmp['unchanged']} metric values")
    if cmp["only_old"]:
        out.append(f"only in {old_name}: " + ", ".join(cmp["only_old"]))
    if cmp["only_new"]:
        out.append(f"only in {new_name}: " + ", ".join(cmp["only_new"]))
    return out
