"""Figures of a bench (matplotlib, drawn off-screen through ``Figure`` without pyplot's global
state): error per pipeline, seconds per stage, and for frame-count sweeps the seconds and error
against the number of selected frames (the paper's Table 1 and Figure 5)."""

from __future__ import annotations

from pathlib import Path

from .summary import mean, ordered, run_label, scaling_rows, stage_seconds

ERROR_METRICS = ("texture_mse_aligned", "diffuse_mse", "corner_error_px")
PLOT_FILES = (
    "error_per_pipeline.png",
    "time_per_stage.png",
    "time_vs_frames.png",
    "error_vs_frames.png",
)
DPI = 100


def _figure(width: float, height: float):
    from difftex.thirdparty import redirect_matplotlib

    redirect_matplotlib()  # its font cache under difftex's, not ~/.cache/matplotlib
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    return fig


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _log_if_wide(ax, values) -> None:
    present = [v for v in values if v is not None and v > 0]
    if present and max(present) / max(min(present), 1e-9) > 30:
        ax.set_yscale("log")


def error_plot(results: dict, path: Path) -> Path | None:
    """Grouped bars: one group per scene, one bar per pipeline, one panel per metric."""
    rows = results["runs"]
    metrics = [m for m in ERROR_METRICS if any(m in r["metrics"] for r in rows)]
    if not metrics:
        return None
    scenes = ordered(r["scene"] for r in rows)
    labels = ordered(run_label(r) for r in rows)
    fig = _figure(max(6.0, 1.1 * len(scenes) + 4), 2.8 * len(metrics))
    axes = fig.subplots(len(metrics), 1, squeeze=False)[:, 0]
    width = 0.8 / max(len(labels), 1)
    for ax, metric in zip(axes, metrics):
        values = []
        for j, label in enumerate(labels):
            ys = []
            for s in scenes:
                row = next((r for r in rows if r["scene"] == s and run_label(r) == label), None)
                ys.append(row["metrics"].get(metric) if row and row["status"] == "ok" else None)
            values += ys
            xs = [i + (j - (len(labels) - 1) / 2) * width for i in range(len(scenes))]
            ax.bar(
                [x for x, y in zip(xs, ys) if y is not None],
                [y for y in ys if y is not None],
                width,
                label=label,
            )
            missing = [x for x, y in zip(xs, ys) if y is None]
            if missing:
                ax.plot(missing, [0] * len(missing), "x", color="red")
        _log_if_wide(ax, values)
        ax.set_xticks(range(len(scenes)), scenes, rotation=20, ha="right")
        ax.set_ylabel(metric)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_title("error per pipeline (lower is better; x = run failed)")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(
        handles, names, fontsize="small", ncols=min(len(labels), 4), loc="outside lower center"
    )
    return _save(fig, path)


def stage_time_plot(results: dict, path: Path) -> Path | None:
    """Horizontal stacked bars of mean seconds per stage, one bar per pipeline."""
    rows = [r for r in results["runs"] if r["status"] == "ok"]
    if not rows:
        return None
    labels = ordered(run_label(r) for r in rows)
    ids = ordered(s["id"] for r in rows for s in r["stages"])
    fig = _figure(9, 1.4 + 0.45 * len(labels))
    ax = fig.subplots()
    left = [0.0] * len(labels)
    for sid in ids:
        widths = [
            mean(stage_seconds(r).get(sid) for r in rows if run_label(r) == label) or 0.0
            for label in labels
        ]
        ax.barh(range(len(labels)), widths, left=left, label=sid)
        left = [a + b for a, b in zip(left, widths)]
    ax.set_yticks(range(len(labels)), labels)
    ax.invert_yaxis()
    ax.set_xlabel("seconds (mean over scenes)")
    ax.set_title("time per stage")
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, fontsize="small", ncols=min(len(ids), 7), loc="outside lower center")
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


def time_vs_frames_plot(results: dict, path: Path) -> Path | None:
    """Seconds of each stage and in total against the number of selected frames."""
    tables = scaling_rows(results)
    tables = {p: t for p, t in tables.items() if len(t) >= 2}
    if not tables:
        return None
    ref = results.get("reference_times")
    fig = _figure(7.5, 4.2 * len(tables))
    axes = fig.subplots(len(tables), 1, squeeze=False)[:, 0]
    for ax, (pipeline, table) in zip(axes, tables.items()):
        xs = [t["frames"] for t in table]
        for sid in ordered(i for t in table for i in t["stages"]):
            ax.plot(xs, [t["stages"].get(sid) for t in table], "o-", ms=3, label=sid)
        ax.plot(xs, [t["total"] for t in table], "s-", color="black", lw=2, label="total")
        if ref:
            pts = sorted((int(k), v) for k, v in ref["seconds"].items())
            ax2 = ax.twinx()
            ax2.plot(
                [p[0] for p in pts], [p[1] for p in pts], "D--", color="grey", label=ref["label"]
            )
            ax2.set_ylabel(f"{ref['label']} seconds", color="grey")
            ax2.set_ylim(bottom=0)
            ax2.legend(fontsize="small", loc="upper center")
        ax.set_xlabel("selected frames")
        ax.set_ylabel("seconds (mean over scenes)")
        ax.set_ylim(bottom=0)
        ax.set_title(f"time against frame count: {pipeline}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="upper left")
    return _save(fig, path)


def error_vs_frames_plot(results: dict, path: Path) -> Path | None:
    rows = [r for r in results["runs"] if r["status"] == "ok" and r.get("frames") is not None]
    counts = sorted({r["frames"] for r in rows})
    metrics = [m for m in ERROR_METRICS[:2] if any(m in r["metrics"] for r in rows)]
    if len(counts) < 2 or not metrics:
        return None
    fig = _figure(7.5, 3.0 * len(metrics))
    axes = fig.subplots(len(metrics), 1, squeeze=False)[:, 0]
    for ax, metric in zip(axes, metrics):
        for pipeline in ordered(r["pipeline"] for r in rows):
            ys = [
                mean(
                    r["metrics"].get(metric)
                    for r in rows
                    if r["pipeline"] == pipeline and r["frames"] == n
                )
                for n in counts
            ]
            ax.plot(counts, ys, "o-", label=pipeline)
        ax.set_ylabel(metric)
        ax.set_xlabel("selected frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    axes[0].set_title("error against frame count (mean over scenes)")
    return _save(fig, path)


def write_plots(results: dict, folder: Path) -> dict[str, Path]:
    """Every figure that the results allow, as PNG files in ``folder``; name -> path."""
    folder = Path(folder)
    for name in PLOT_FILES:
        (folder / name).unlink(missing_ok=True)
    sweep = any(r.get("frames") is not None for r in results["runs"])
    made = {  # a frame sweep shows its errors against the frame count instead
        "error per pipeline": None
        if sweep
        else error_plot(results, folder / "error_per_pipeline.png"),
        "time per stage": stage_time_plot(results, folder / "time_per_stage.png"),
        "time against frame count": time_vs_frames_plot(results, folder / "time_vs_frames.png"),
        "error against frame count": error_vs_frames_plot(results, folder / "error_vs_frames.png"),
    }
    return {k: v for k, v in made.items() if v is not None}
