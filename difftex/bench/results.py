"""Bench results: one row per run, written as results.json and results.csv.

The metrics in a row are the ``metrics`` of the run's report.json, i.e. what
:func:`difftex.metrics.compute_metrics` gave inside the runner: the bench never recomputes them.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import socket
from pathlib import Path

from difftex.errors import DifftexError

RESULTS_VERSION = 1

#: +1: higher is better, -1: lower is better, 0: a property of the scene, not of the method
METRIC_DIRECTION = {
    "diffuse_mse": -1,
    "texture_mse": -1,
    "texture_mse_aligned": -1,
    "corner_error_px": -1,
    "diffuse_psnr": +1,
    "texture_psnr": +1,
    "texture_ssim": +1,
    "diffuse_ssim": +1,
    "highlight_residual": -1,
    "highlight_residual_reference": 0,
    "highlight_pixels": 0,
    "floor_mse": 0,
    "diffuse_mse_floor": -1,
    "texture_floor_mse": 0,
}
#: measured resources, lower is better; never part of the serial == Dask comparison
RESOURCE_DIRECTION = {"seconds_total": -1, "peak_rss_mb": -1}
#: the row fields that must not depend on how or where a run was scheduled
COMPARABLE_FIELDS = (
    "id",
    "scene",
    "split",
    "pipeline",
    "frames",
    "status",
    "error",
    "metrics",
    "frames_total",
    "frames_selected",
    "frames_kept",
    "selected",
    "used",
    "corners",
    "texture_size",
)


class ResultsError(DifftexError):
    """A results.json that cannot be read or compared."""


def metric_keys() -> tuple[str, ...]:
    from difftex.metrics import METRIC_KEYS

    return tuple(METRIC_KEYS)


def comparable(row: dict) -> dict:
    """The part of a row that is independent of timing, memory and scheduling."""
    return {k: row.get(k) for k in COMPARABLE_FIELDS}


def build_row(combo, result: dict, capture: str) -> dict:
    report = result.get("report") or {}
    frames = report.get("frames") or {}
    selected, used = frames.get("selected"), frames.get("used")
    return {
        "id": combo.id,
        "scene": combo.input.name,
        "scene_kind": combo.input.kind,
        "split": combo.input.split,
        "family": combo.input.family,
        "pipeline": combo.pipeline.name,
        "frames": combo.frames,
        "status": result.get("status", "error"),
        "error": result.get("error"),
        "capture": capture,
        "out": f"runs/{combo.id}",
        "overrides": list(combo.overrides),
        "metrics": dict(report.get("metrics") or {}),
        "stages": [
            {
                "id": s["id"],
                "plugin": s["plugin"],
                "seconds": s["seconds"],
                "cached": s.get("cached", False),
            }
            for s in report.get("stages", [])
        ],
        "seconds_total": report.get("seconds_total"),
        "process_seconds": result.get("process_seconds"),
        "peak_rss_mb": result.get("peak_rss_mb"),
        "baseline_rss_mb": result.get("baseline_rss_mb"),
        "frames_total": frames.get("total"),
        "frames_selected": len(selected) if selected is not None else None,
        "frames_kept": len(used) if used is not None else None,
        "selected": selected,
        "used": used,
        "corners": report.get("corners"),
        "texture_size": report.get("texture_size"),
        "warnings": report.get("warnings", []),
    }


def check_row(row: dict, expectations) -> list[dict]:
    """One check per bound of every expectation that applies to the row."""
    checks = []
    for exp in expectations:
        for side, bounds in (("max", exp.max), ("min", exp.min)):
            for metric, limit in bounds.items():
                value = row["metrics"].get(metric) if row["status"] == "ok" else None
                ok = value is not None and (value <= limit if side == "max" else value >= limit)
                checks.append(
                    {
                        "id": row["id"],
                        "metric": metric,
                        "bound": side,
                        "limit": limit,
                        "value": value,
                        "ok": bool(ok),
                        "suite_line": exp.line,
                        "note": None
                        if value is not None
                        else (
                            f"run {row['status']}"
                            if row["status"] != "ok"
                            else "metric not computed"
                        ),
                    }
                )
    return checks


def machine_info() -> dict:
    import cv2
    import numpy as np

    from difftex import __version__

    return {
        "hostname": socket.gethostname(),
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or None,
        "python": platform.python_version(),
        "difftex": __version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
    }


def build_results(
    suite,
    combos,
    by_id: dict,
    captures: dict,
    out: Path,
    settings: dict,
    started_at: str,
    seconds: float,
) -> dict:
    rows, checks = [], []
    for combo in combos:
        result = by_id.get(combo.id, {"status": "error", "error": "no result came back"})
        row = build_row(combo, result, captures[combo.input.name]["capture"])
        rows.append(row)
        checks.extend(check_row(row, suite.expectations_for(combo)))
    return {
        "difftex_bench_results": RESULTS_VERSION,
        "suite": str(suite.path),
        "name": suite.name,
        "description": suite.description,
        "out": str(out),
        "started": started_at,
        "seconds": round(seconds, 2),
        "settings": settings,
        "machine": machine_info(),
        "inputs": [
            {
                "name": i.name,
                "kind": i.kind,
                "path": str(i.path),
                "sets": i.sets,
                "split": i.split,
                "family": i.family,
                "capture": captures[i.name]["capture"],
                "render_seconds": captures[i.name]["seconds"],
                "render_error": captures[i.name].get("error"),
            }
            for i in suite.inputs
        ],
        "pipelines": [
            {"name": p.name, "path": str(p.path), "overrides": list(p.overrides)}
            for p in suite.pipelines
        ],
        "frames": suite.frames,
        "reference_times": _jsonable_reference(suite.reference_times),
        "runs": rows,
        "checks": checks,
    }


def _jsonable_reference(ref: dict | None) -> dict | None:
    if ref is None:
        return None
    return {"label": ref["label"], "seconds": {str(k): v for k, v in ref["seconds"].items()}}


# --------------------------------------------------------------------------- files


def write_results_json(results: dict, path: Path) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, path)


def stage_ids(rows: list[dict]) -> list[str]:
    """Stage ids in first-seen order over all rows."""
    ids: list[str] = []
    for row in rows:
        for s in row["stages"]:
            if s["id"] not in ids:
                ids.append(s["id"])
    return ids


def csv_columns(rows: list[dict]) -> list[str]:
    present = {k for r in rows for k in r["metrics"]}
    metrics = [k for k in metric_keys() if k in present]
    return (
        ["id", "scene", "split", "pipeline", "frames", "status"]
        + metrics
        + [
            "frames_total",
            "frames_selected",
            "frames_kept",
            "seconds_total",
            "process_seconds",
            "peak_rss_mb",
        ]
        + [f"seconds_{s}" for s in stage_ids(rows)]
        + ["error"]
    )


def write_results_csv(results: dict, path: Path) -> None:
    rows = results["runs"]
    columns = csv_columns(rows)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            flat = {
                k: row.get(k)
                for k in columns
                if not k.startswith("seconds_") or k == "seconds_total"
            }
            flat.update(row["metrics"])
            for s in row["stages"]:
                flat[f"seconds_{s['id']}"] = s["seconds"]
            writer.writerow({k: ("" if flat.get(k) is None else flat.get(k)) for k in columns})


def load_results(path: str | Path) -> dict:
    """Read a results.json written by ``difftex bench``."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(
            "results file not found", path, fix="pass the results.json of a previous difftex bench"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsError(
            f"cannot read results: {exc}",
            path,
            fix="pass the results.json of a previous difftex bench",
        ) from None
    if not isinstance(data, dict) or data.get("difftex_bench_results") != RESULTS_VERSION:
        raise ResultsError(
            "not a difftex bench results file (difftex_bench_results: 1 missing)",
            path,
            fix="pass the results.json of a previous difftex bench",
        )
    return data


def write_outputs(results: dict, out: Path) -> None:
    """results.json, results.csv, summary.md, plots/ and report.html in ``out``."""
    from .html import write_report
    from .plots import write_plots
    from .summary import write_summary

    out = Path(out)
    write_results_json(results, out / "results.json")
    write_results_csv(results, out / "results.csv")
    plots = write_plots(results, out / "plots")
    write_summary(results, out / "summary.md", plots)
    write_report(results, out / "report.html", plots)
