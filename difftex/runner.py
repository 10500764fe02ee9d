"""Runs a pipeline on a capture and writes the run directory.

The runner is the only place that knows about caching, timing and output files; stages only see
their inputs and a :class:`~difftex.stage.StageContext`. It knows no slot name: what becomes a
run file or feeds the metrics is what the stages declare (``Stage.products``, see
:mod:`difftex.products`), what goes into report.json what they contribute
(``Stage.report_fragment``), and progress and test stop points are hooks
(:mod:`difftex.hooks`), none by default.
"""

from __future__ import annotations

import hashlib
import logging
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__, run_warnings
from . import products as run_products
from .artifacts import Artifact, jsonable, register_artifact_type
from .cache import StageCache, code_digest, stage_key
from .capture import Capture
from .errors import StageError
from .hooks import HookManager, Progress, as_hooks  # noqa: F401 - Progress: the old import path
from .imageio import from_float
from .memory import return_free_memory
from .outdir import OutputDir
from .pipeline import SOURCE, Pipeline, StageSpec
from .stage import StageContext, merge_fragment

log = logging.getLogger("difftex")


class DebugPictures(Artifact):
    """A stage's debug pictures (name -> uint8 array), cached beside its outputs so a rerun
    from the cache writes the same OUT/debug/ as the run that computed it."""

    kind = "debug_pictures"

    def __init__(self, images: dict[str, np.ndarray]):
        self.images = images

    def to_state(self):
        return {"names": sorted(self.images)}, {
            f"p{i}": self.images[name] for i, name in enumerate(sorted(self.images))
        }

    @classmethod
    def from_state(cls, meta, arrays):
        return cls({name: arrays[f"p{i}"] for i, name in enumerate(meta["names"])})


register_artifact_type(DebugPictures)


def _debug_key(key: str) -> str:
    """The cache key of the debug pictures of the stage execution ``key``."""
    return hashlib.sha256(f"{key}:debug".encode()).hexdigest()


class InternalError(RuntimeError):
    """A stage broke its contract (bug in a plugin): exit 1, not 2."""


def run_pipeline(
    pipeline: Pipeline,
    capture: Capture,
    out: str | Path,
    *,
    use_cache: bool = True,
    cache_dir: Path | None = None,
    overwrite: bool = False,
    debug: bool = True,
    progress: Any = None,
    hooks: Any = None,
    capture_label: str | None = None,
    previewer: Any = None,
) -> dict:
    """Run ``pipeline`` on ``capture`` into ``out``; returns the report dict (also written).

    ``hooks``: a hook or a list of hooks (:mod:`difftex.hooks`) told of the run's progress;
    ``progress``: one more hook, called first (kept for callers that pass a ``Progress``).
    Without either, nothing is shown."""
    hooks = as_hooks([progress, *as_hooks(hooks).hooks])
    outdir = OutputDir(out, overwrite=overwrite, forbidden_inside=capture.root)
    outdir.claim()
    try:
        hooks.before_run(pipeline, len(pipeline.stages))
        report = _execute(
            pipeline, capture, outdir, use_cache, cache_dir, debug, hooks, capture_label, previewer
        )
        hooks.reporting(report, outdir, capture)  # e.g. report.html, staged and recorded
        outdir.write_report(report)
        hooks.before_commit()
        outdir.commit(before_report=hooks.before_report)
        return report
    finally:
        try:
            hooks.after_run()
        finally:
            outdir.release()


def _execute(
    pipeline: Pipeline,
    capture: Capture,
    outdir: OutputDir,
    use_cache: bool,
    cache_dir,
    debug: bool,
    hooks: HookManager,
    capture_label,
    previewer=None,
) -> dict:
    started = time.perf_counter()
    cache = StageCache(cache_dir) if use_cache else None
    capture_digest = capture.digest()
    values: dict[tuple[str, str], Any] = {(SOURCE, SOURCE): capture}
    digests: dict[tuple[str, str], str] = {(SOURCE, SOURCE): capture_digest}
    stage_reports = []
    fragments: dict[str, Any] = {}  # the stages' report fragments, merged in stage order
    chosen: dict[str, Artifact] = {}  # product name -> the last artifact declared for it
    warnings_all: list[run_warnings.RunWarning] = []
    order = pipeline.order()
    if cache:
        # every stage's code read now, as the process imported it: a file edited while the
        # run goes on must not put the old code's result under the new code's key
        for spec in order:
            code_digest(spec.cls)

    pictures: dict[str, np.ndarray] = {}  # the current stage's debug pictures, for the cache

    def debug_writer(name: str, image: np.ndarray):
        if image.dtype != np.uint8:
            image = from_float(np.asarray(image, dtype=np.float32), np.uint8)
        pictures[name] = image
        outdir.write_image(f"debug/{name}.png", image)

    for n, spec in enumerate(order, start=1):
        inputs = {slot: values[src] for slot, src in spec.inputs.items()}
        input_digests = {slot: digests[src] for slot, src in spec.inputs.items()}
        # the code digest (parsing the stage's package) matters only to the cache
        key = stage_key(
            plugin=spec.use,
            version=spec.cls.version,
            code=code_digest(spec.cls) if cache else "",
            params=spec.params,
            seed=pipeline.seed,
            stage_id=spec.id,
            inputs=input_digests,
            context=spec.cls.cache_context(spec.params),
        )
        t0 = time.perf_counter()
        cached = cache.load(key, spec.cls.outputs) if cache else None
        if cached is not None and debug:
            # a stage from the cache writes the debug pictures it drew when it ran; an entry
            # stored by a --no-debug run has none, so the stage runs again to draw them
            drawn = cache.load(_debug_key(key), {"pictures": DebugPictures})
            if drawn is None:
                cached = None
            else:
                for name, image in drawn[0]["pictures"].images.items():
                    debug_writer(name, image)
        if cached is not None:
            outputs, saved = cached
            record, seconds = saved.get("record", {}), saved.get("seconds", 0.0)
            stage_warnings = [
                run_warnings.RunWarning.from_json(w, spec.id) for w in saved.get("warnings", [])
            ]
        else:
            pictures.clear()
            ctx = StageContext(
                spec.id,
                spec.params,
                pipeline.seed,
                progress=hooks.frames,
                debug_writer=debug_writer if debug else None,
            )
            try:
                outputs = spec.cls().run(ctx, **inputs)
            except MemoryError:
                raise StageError(
                    f"stage {spec.id!r} ({spec.use}) ran out of memory",
                    pipeline.path,
                    fix="lower its size parameters ('difftex "
                    "plugins' lists them) or use smaller frames",
                ) from None
            seconds = time.perf_counter() - t0
            _check_outputs(spec, outputs)
            record, stage_warnings = jsonable(ctx.record), list(ctx.run_warnings)
            if cache:
                cache.store(
                    key,
                    outputs,
                    {
                        "record": record,
                        "seconds": seconds,
                        "warnings": [w.to_json() for w in stage_warnings],
                    },
                )
                if debug:
                    cache.store(_debug_key(key), {"pictures": DebugPictures(dict(pictures))}, {})
        return_free_memory()  # what the stage freed, before the next one allocates
        hooks.after_stage(n, len(order), spec, time.perf_counter() - t0, cached is not None)
        _announce(stage_warnings, warnings_all)
        for slot, artifact in outputs.items():
            values[(spec.id, slot)] = artifact
            digests[(spec.id, slot)] = hashlib.sha256(f"{key}:{slot}".encode()).hexdigest()
        for slot, name in spec.cls.products.items():
            chosen[name] = outputs[slot]
        merge_fragment(fragments, jsonable(spec.cls().report_fragment(outputs)))
        stage_reports.append(
            {
                "id": spec.id,
                "plugin": spec.use,
                "params": jsonable(spec.params),
                "seconds": round(float(seconds), 4),
                "cached": cached is not None,
                "record": record,
            }
        )

    capture.forget_frames()  # the stages are done: only the reference is read from here
    return_free_memory()
    report = _report(pipeline, capture, fragments, stage_reports, capture_label)
    for name, data in run_products.run_files(capture, chosen, previewer).items():
        outdir.write_bytes(name, data)  # previewer: renders preview.png (None: no preview)
    _announce(
        run_warnings.run_level(
            report, capture, getattr(pipeline, "min_frames", run_warnings.DEFAULT_MIN_FRAMES)
        ),
        warnings_all,
    )
    glare, glare_picture, glare_figures = run_warnings.glare_left(capture, chosen, run_products)
    if glare_figures:
        report["glare_left"] = glare_figures
    if glare is not None:
        if debug:
            outdir.write_image(run_warnings.GLARE_PICTURE, glare_picture)
        else:
            glare = run_warnings.RunWarning(glare.code, glare.message)
        _announce([glare], warnings_all)
    if warnings_all:
        report["warnings"] = [w.to_json() for w in warnings_all]
    details: dict = {}
    return_free_memory()
    report["metrics"] = _metrics(capture, chosen, details)
    if not report["metrics"]:
        del report["metrics"]
    elif details:
        report["metrics_details"] = jsonable(details)
    report["seconds_total"] = round(time.perf_counter() - started, 4)
    return report


def _announce(new: list, into: list) -> None:
    """Log each warning of ``new`` not yet in ``into`` once (the CLI shows it as
    ``difftex: warning: ...``) and keep it."""
    for w in run_warnings.unique(new):
        if all((w.code, w.message, w.stage) != (o.code, o.message, o.stage) for o in into):
            log.warning("warning: %s", w.line())
            into.append(w)


def _check_outputs(spec: StageSpec, outputs) -> None:
    if not isinstance(outputs, dict):
        raise InternalError(f"stage {spec.use} returned {type(outputs).__name__}, not a dict")
    for slot, cls in spec.cls.outputs.items():
        if slot not in outputs:
            raise InternalError(f"stage {spec.use} did not produce its output {slot!r}")
        if isinstance(cls, type) and not isinstance(outputs[slot], cls):
            raise InternalError(
                f"stage {spec.use} output {slot!r} is "
                f"{type(outputs[slot]).__name__}, not {cls.__name__}"
            )
        if not isinstance(outputs[slot], Artifact):
            raise InternalError(f"stage {spec.use} output {slot!r} is not an Artifact")


def _frames_section(capture: Capture, fragment: dict) -> dict:
    """The report's ``frames`` from the stages' merged ``frames`` fragments: each frame not used
    gets the reason a stage gave, else why the framework left it out."""
    selected = list(fragment.get("selected", capture.usable))
    used = list(fragment.get("used", selected))
    reasons = fragment.get("dropped", {})
    dropped: dict[str, str] = {}
    selected_set, used_set = set(selected), set(used)
    for frame in capture.frames:
        i = frame.index
        if i in used_set:
            continue
        if str(i) in reasons:
            reason = reasons[str(i)]
        elif i in capture.unusable:
            reason = f"unusable frame: {capture.unusable[i]}"
        elif i not in selected_set:
            reason = "not selected"
        else:
            reason = "not used by the compositor"
        dropped[str(i)] = reason
    section = {
        "total": len(capture.frames),
        "selected": selected,
        "used": used,
        "ncc": fragment.get("ncc", {}),
        "homographies": fragment.get("homographies", {}),
        "dropped": dropped,
    }
    return {**section, **{k: v for k, v in fragment.items() if k not in section}}


def _report(
    pipeline: Pipeline, capture: Capture, fragments: dict, stages: list, capture_label
) -> dict:
    import cv2

    report: dict[str, Any] = {
        "difftex_report": 1,
        "pipeline": str(pipeline.path),
        "pipeline_name": pipeline.name,
        "capture": capture_label or str(capture.root),
        "seed": pipeline.seed,
        "stages": stages,
        "frames": _frames_section(capture, fragments.get("frames", {})),
    }
    for key, value in fragments.items():
        if key not in report:  # a stage may add keys, never replace the framework's
            report[key] = value
    device = next(
        (
            s["record"].get("opencl_device")
            for s in stages
            if isinstance(s.get("record"), dict) and s["record"].get("opencl_device")
        ),
        None,
    )
    report["versions"] = {
        "difftex": __version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "opencl_device": device or "none (no OpenCL stage ran)",
    }
    return report


def _metrics(capture: Capture, chosen: dict, details: dict) -> dict:
    """DESIGN.md section 4 metrics against the capture's ground truth, when it has one.

    Computed on the products as written (quantised like the frames, in their stored integers),
    not on the float arrays; likewise the reference frame and the truth images."""
    if capture.truth is None:
        return {}
    from . import metrics

    values = metrics.compute_metrics(
        truth=capture.truth,
        reference_frame=capture.load_raw(capture.reference),
        details=details,
        **run_products.metric_inputs(capture, chosen),
    )
    return {
        k: (v if isinstance(v, int) or v is None else round(float(v), 6)) for k, v in values.items()
    }


def default_out_dir(pipeline: Pipeline, base: Path | None = None) -> Path:
    """``runs/<pipeline name>-<timestamp>`` under the working directory, never reused."""
    base = base or Path.cwd() / "runs"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    candidate = base / f"{pipeline.name}-{stamp}"
    n = 1
    while candidate.exists():
        n += 1
        candidate = base / f"{pipeline.name}-{stamp}-{n}"
    return candidate
