"""summary.md: Markdown tables of a bench's results.

For each metric a pipeline x scene table (the best value in each scene's column in bold), then
time and memory, the per-stage seconds, and, when the suite sweeps frame counts, the scaling
table (seconds per stage against the number of selected frames, as the paper's Table 1).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from .results import METRIC_DIRECTION, RESOURCE_DIRECTION, stage_ids

DIRECTIONS = {**METRIC_DIRECTION, **RESOURCE_DIRECTION}

#: the metrics tabulated in summary.md and report.html (all of them are in results.csv)
SUMMARY_METRICS = (
    "texture_mse_aligned",
    "texture_mse",
    "diffuse_mse",
    "corner_error_px",
    "texture_ssim",
    "diffuse_ssim",
    "highlight_residual",
    "diffuse_mse_floor",
    "floor_mse",
    "texture_floor_mse",
)
METRIC_NOTES = {
    "texture_mse_aligned": "MSE of texture.png against the truth after ECC alignment, interior "
    "(radiometric error; the paper's 1.83)",
    "texture_mse": "MSE of texture.png against the resampled truth (also charges geometry)",
    "diffuse_mse": "MSE of diffuse.png against diffuse_reference inside the eroded true quad",
    "corner_error_px": "mean distance of the fitted corners to the true ones, reference pixels",
    "texture_ssim": "SSIM of texture.png against the truth",
    "diffuse_ssim": "SSIM of diffuse.png inside the true quad",
    "highlight_residual": "mean positive error left where the reference frame has highlights "
    "(levels)",
    "diffuse_mse_floor": "MSE of diffuse.png against diffuse_floor_reference: the error the "
    "method leaves beyond the specular floor every frame carries",
    "floor_mse": "MSE the specular floor alone costs (the least specular any frame recorded, "
    "per pixel): a property of the capture, the same for every pipeline",
    "texture_floor_mse": "the same in texture space, on texture_mse_aligned's interior: the "
    "least texture_mse_aligned a per-pixel envelope reaches without a "
    "prior on the floor",
}


def run_label(row: dict) -> str:
    """A row's pipeline, with its frame count when the suite sweeps counts."""
    return row["pipeline"] if row.get("frames") is None else f"{row['pipeline']} @{row['frames']}"


def fmt(value, metric: str | None = None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if metric and metric.endswith("ssim"):
        return f"{value:.4f}"
    a = abs(value)
    return f"{value:.0f}" if a >= 100 else f"{value:.1f}" if a >= 10 else f"{value:.2f}"


def fmt_count(value) -> str:
    """A count or a mean of counts: whole numbers without decimals."""
    if value is None:
        return "-"
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


def ordered(values) -> list:
    seen: list = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen


def best_of(values: list, direction: int):
    """The best of the non-missing ``values`` (None when direction is 0 or all missing)."""
    present = [v for v in values if v is not None]
    if not present or direction == 0:
        return None
    return max(present) if direction > 0 else min(present)


def metric_table(
    rows: list[dict], metric: str, extra_rows=(), mean_column: bool = False
) -> list[str]:
    """Markdown lines: one row per run label, one column per scene, best per column in bold;
    with ``mean_column`` a last column of each label's mean over the scenes it ran on ok
    (a failed run leaves the mean out: "-")."""
    scenes = ordered(r["scene"] for r in rows)
    labels = ordered(run_label(r) for r in rows)
    cell = {
        (run_label(r), r["scene"]): (r["metrics"].get(metric) if r["status"] == "ok" else None)
        for r in rows
    }
    failed = {(run_label(r), r["scene"]) for r in rows if r["status"] != "ok"}
    direction = DIRECTIONS.get(metric, 0)
    best = {s: best_of([cell.get((label, s)) for label in labels], direction) for s in scenes}
    columns = scenes + (["mean"] if mean_column else [])
    lines = ["| pipeline | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for label in labels:
        cells = []
        for s in scenes:
            v = cell.get((label, s))
            text = "failed" if (label, s) in failed else fmt(v, metric)
            if v is not None and v == best[s] and len(labels) > 1:
                text = f"**{text}**"
            cells.append(text)
        if mean_column:
            values = [cell.get((label, s)) for s in scenes]
            complete = all(v is not None for v in values)
            cells.append(fmt(mean(values), metric) if complete else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, values in extra_rows:
        cells = [fmt(values.get(s), metric) for s in scenes]
        if mean_column:
            cells.append(fmt(mean(values.get(s) for s in scenes), metric))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


#: how summary.md heads each split's tables (held-out first: the figures that count)
SPLIT_TITLES = {"heldout": "held-out scenes", "train": "train scenes", None: "other inputs"}


def split_groups(rows: list[dict]) -> list[tuple[str | None, list[dict]]]:
    """Rows grouped by split, held-out first, then train, then inputs outside any family;
    one group of every row (split None) when the suite has no families."""
    if not any(r.get("split") for r in rows):
        return [(None, rows)]
    return [
        (split, [r for r in rows if r.get("split") == split])
        for split in ("heldout", "train", None)
        if any(r.get("split") == split for r in rows)
    ]


def split_tables(rows: list[dict], metric: str, extra_rows=()) -> list[str]:
    """:func:`metric_table` per split (held-out first, each with a mean over its scenes), or
    the one table when the suite has no families."""
    groups = split_groups(rows)
    if len(groups) == 1 and groups[0][0] is None:
        return metric_table(rows, metric, extra_rows)
    lines: list[str] = []
    for split, group in groups:
        scenes = set(r["scene"] for r in group)
        extra = [
            (label, {s: v for s, v in values.items() if s in scenes})
            for label, values in extra_rows
        ]
        lines += [f"**{SPLIT_TITLES[split]}**", ""]
        lines += metric_table(group, metric, extra, mean_column=True) + [""]
    return lines[:-1]


def mean(values) -> float | None:
    present = [float(v) for v in values if v is not None]
    return sum(present) / len(present) if present else None


def stage_seconds(row: dict) -> dict[str, float]:
    return {s["id"]: s["seconds"] for s in row["stages"]}


def stage_table(rows: list[dict]) -> list[str]:
    """Per run label: mean seconds of each stage over the scenes, total, memory, frames."""
    ok = [r for r in rows if r["status"] == "ok"]
    ids = stage_ids(ok)
    lines = [
        "| pipeline | runs | " + " | ".join(ids) + " | total s | peak RSS MB | selected | kept |",
        "|---|---:|" + "---:|" * (len(ids) + 4),
    ]
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in ok:
        groups[run_label(r)].append(r)
    for label in ordered(run_label(r) for r in ok):
        g = groups[label]
        cached = {s["id"] for r in g for s in r["stages"] if s.get("cached")}
        cells = [
            fmt(mean(stage_seconds(r).get(i) for r in g)) + ("&nbsp;c" if i in cached else "")
            for i in ids
        ]
        lines.append(
            f"| {label} | {len(g)} | "
            + " | ".join(cells)
            + f" | {fmt(mean(r['seconds_total'] for r in g))}"
            + f" | {fmt(mean(r['peak_rss_mb'] for r in g))}"
            + f" | {fmt_count(mean(r['frames_selected'] for r in g))}"
            + f" | {fmt_count(mean(r['frames_kept'] for r in g))} |"
        )
    return lines


def scaling_rows(results: dict) -> dict[str, list[dict]]:
    """Per pipeline: one dict per frame count with mean seconds per stage over the scenes."""
    rows = [r for r in results["runs"] if r["status"] == "ok" and r.get("frames") is not None]
    out: dict[str, list[dict]] = {}
    for pipeline in ordered(r["pipeline"] for r in rows):
        mine = [r for r in rows if r["pipeline"] == pipeline]
        table = []
        for n in sorted({r["frames"] for r in mine}):
            g = [r for r in mine if r["frames"] == n]
            ids = stage_ids(g)
            table.append(
                {
                    "frames": n,
                    "runs": len(g),
                    "stages": {i: mean(stage_seconds(r).get(i) for r in g) for i in ids},
                    "total": mean(r["seconds_total"] for r in g),
                    "selected": mean(r["frames_selected"] for r in g),
                    "kept": mean(r["frames_kept"] for r in g),
                    "peak_rss_mb": mean(r["peak_rss_mb"] for r in g),
                    "cached": any(s.get("cached") for r in g for s in r["stages"]),
                }
            )
        out[pipeline] = table
    return out


def scaling_table(results: dict) -> list[str]:
    ref = results.get("reference_times") or None
    lines: list[str] = []
    for pipeline, table in scaling_rows(results).items():
        ids = ordered(i for t in table for i in t["stages"])
        head = "| frames | selected | kept | " + " | ".join(ids) + " | total s | peak RSS MB |"
        if ref:
            head += f" {ref['label']} s |"
        lines += [f"### {pipeline}", "", head, "|" + "---:|" * (len(ids) + 5 + (1 if ref else 0))]
        for t in table:
            cells = [fmt(t["stages"].get(i)) for i in ids]
            line = (
                f"| {t['frames']} | {fmt_count(t['selected'])} | {fmt_count(t['kept'])} | "
                + " | ".join(cells)
                + f" | {fmt(t['total'])} | {fmt(t['peak_rss_mb'])} |"
            )
            if ref:
                ref_s = ref["seconds"].get(str(t["frames"]))
                line += f" {'-' if ref_s is None else f'{ref_s:g}'} |"
            lines.append(line)
        if any(t["cached"] for t in table):
            lines += [
                "",
                "Some stages came from the stage cache: their seconds are those "
                "recorded when they were computed.",
            ]
        lines.append("")
    return lines


def checks_section(results: dict) -> list[str]:
    checks = results.get("checks") or []
    if not checks:
        return []
    failed = [c for c in checks if not c["ok"]]
    lines = ["## Checks", "", f"{len(checks) - len(failed)} of {len(checks)} expectations met."]
    if failed:
        lines += ["", "| run | metric | bound | value | note |", "|---|---|---|---:|---|"]
        for c in failed:
            lines.append(
                f"| {c['id']} | {c['metric']} | {c['bound']} {fmt(c['limit'])} | "
                f"{fmt(c['value'])} | {c['note'] or ''} |"
            )
    return lines + [""]


def header_lines(results: dict) -> list[str]:
    runs = results["runs"]
    ok = sum(r["status"] == "ok" for r in runs)
    s, m = results["settings"], results["machine"]
    cache = "stage cache on" if s["cache"] else "stage cache off"
    if s.get("split", "all") != "all":
        cache += f"; only the {SPLIT_TITLES[s['split']]}"
    return [
        f"# difftex bench: {results['name']}",
        "",
        results.get("description") or "",
        "",
        f"Suite `{results['suite']}`: {len(runs)} runs ({ok} ok) in {results['seconds']:.0f} s "
        f"on {m['hostname']} ({m['cpus']} CPUs, Python {m['python']}, OpenCV {m['opencv']}); "
        f"{s['executor']}; {cache}; started {results['started']}.",
        "",
    ]


def summary_lines(results: dict, plots: dict[str, Path] | None = None) -> list[str]:
    rows = results["runs"]
    lines = header_lines(results) + checks_section(results)
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        lines += ["## Failed runs", "", "| run | status | error |", "|---|---|---|"]
        lines += [
            f"| {r['id']} | {r['status']} | {(r['error'] or '').replace('|', '/')} |" for r in bad
        ]
        lines.append("")
    present = {k for r in rows for k in r["metrics"]}
    for metric in SUMMARY_METRICS:
        if metric not in present:
            continue
        better = {1: "higher is better", -1: "lower is better"}.get(
            METRIC_DIRECTION[metric], "a property of the capture"
        )
        extra = []
        if metric == "highlight_residual":
            ref = {r["scene"]: r["metrics"].get("highlight_residual_reference") for r in rows}
            extra = [("(reference frame, no method)", ref)]
        lines += [f"## {metric} ({better})", "", METRIC_NOTES.get(metric, ""), ""]
        lines += split_tables(rows, metric, extra) + [""]
    lines += [
        "## Time and memory",
        "",
        "Mean over the scenes; seconds per stage as report.json records them "
        "(c: some came from the stage cache, with the seconds recorded when computed); "
        "peak RSS of the worker process running the pipeline.",
        "",
    ]
    lines += stage_table(rows) + [""]
    lines += ["## seconds_total (lower is better)", ""]
    lines += split_tables([_as_metric(r, "seconds_total") for r in rows], "seconds_total") + [""]
    lines += ["## peak_rss_mb (lower is better)", ""]
    lines += split_tables([_as_metric(r, "peak_rss_mb") for r in rows], "peak_rss_mb") + [""]
    if any(r.get("frames") is not None for r in rows):
        lines += [
            "## Scaling: seconds against selected frames",
            "",
            f"Frame counts are applied as `--set {results['settings']['frames_param']}=N`; "
            "mean over the scenes.",
            "",
        ]
        lines += scaling_table(results)
    for name, path in (plots or {}).items():
        lines += [f"![{name}](plots/{Path(path).name})", ""]
    return lines


def _as_metric(row: dict, key: str) -> dict:
    """The row with a resource figure standing in as its only metric (to reuse the tables)."""
    return dict(row, metrics={key: row.get(key)})


def write_summary(results: dict, path: Path, plots: dict[str, Path] | None = None) -> None:
    Path(path).write_text("\n".join(summary_lines(results, plots)).rstrip() + "\n")
