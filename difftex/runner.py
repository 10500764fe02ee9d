"""Runs a pipeline on a capture and writes the run directory.

The runner is the only place that knows about caching, timing, progress and output files; stages
only see their inputs and a :class:`~difftex.stage.StageContext`.
"""
from __future__ import annotations

import hashlib
import logging
import platform
import sys
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import __version__
from .artifacts import (Alignment, Artifact, Image, Quad, Scores, Selection, jsonable,
                        register_artifact_type)
from .cache import StageCache, code_digest, stage_key
from .capture import Capture
from .imageio import from_float
from .errors import StageError
from .outdir import OutputDir, stop_point
from .pipeline import SOURCE, Pipeline, StageSpec
from .stage import StageContext

log = logging.getLogger("difftex")


class Progress:
    """Per-stage and per-frame progress: tqdm bars on a terminal, plain log lines otherwise."""

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if enabled is None else enabled
        self._bar = None

    def start(self, total: int) -> None:
        if self.tty:
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc="difftex", unit="stage", file=self.stream,
                             position=0, leave=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def frames(self, items: Iterable, total: int | None, desc: str):
        if self.tty:
            from tqdm import tqdm
            yield from tqdm(items, total=total, desc=f"  {desc}", leave=False, unit="frame",
                            file=self.stream, position=1)
            return
        count = 0
        for item in items:
            count += 1
            yield item
        log.debug("%s: %d items", desc, count)

    def stage(self, index: int, total: int, spec: StageSpec, seconds: float, cached: bool):
        note = "cached" if cached else f"{seconds:.2f} s"
        if self._bar is not None:
            self._bar.set_postfix_str(f"{spec.id} ({spec.use}) {note}")
            self._bar.update(1)
            log.debug("[%d/%d] %s (%s): %s", index, total, spec.id, spec.use, note)
        else:
            log.info("[%d/%d] %s (%s): %s", index, total, spec.id, spec.use, note)


class DebugPictures(Artifact):
    """A stage's debug pictures (name -> uint8 array), cached beside its outputs so a rerun
    from the cache writes the same OUT/debug/ as the run that computed it."""

    kind = "debug_pictures"

    def __init__(self, images: dict[str, np.ndarray]):
        self.images = images

    def to_state(self):
        return {"names": sorted(self.images)}, {f"p{i}": self.images[name] for i, name
                                                  in enumerate(sorted(self.images))}

    @classmethod
    def from_state(cls, meta, arrays):
        return cls({name: arrays[f"p{i}"] for i, name in enumerate(meta["names"])})


register_artifact_type(DebugPictures)


def _debug_key(key: str) -> str:
    """The cache key of the debug pictures of the stage execution ``key``."""
    return hashlib.sha256(f"{key}:debug".encode()).hexdigest()


class InternalError(RuntimeError):
    """A stage broke its contract (bug in a plugin): exit 1, not 2."""


def run_pipeline(pipeline: Pipeline, capture: Capture, out: str | Path, *,
                 use_cache: bool = True, cache_dir: Path | None = None, overwrite: bool = False,
                 debug: bool = True, progress: Progress | None = None,
                 capture_label: str | None = None) -> dict:
    """Run ``pipeline`` on ``capture`` into ``out``; returns the report dict (also written)."""
    progress = progress or Progress()
    outdir = OutputDir(out, overwrite=overwrite, forbidden_inside=capture.root)
    outdir.claim()
    progress.start(len(pipeline.stages))
    try:
        report = _execute(pipeline, capture, outdir, use_cache, cache_dir, debug, progress,
                          capture_label)
        outdir.write_report(report)
        stop_point("commit")
        outdir.commit()
        return report
    finally:
        progress.close()
        outdir.release()


def _execute(pipeline: Pipeline, capture: Capture, outdir: OutputDir, use_cache: bool,
             cache_dir, debug: bool, progress: Progress, capture_label) -> dict:
    started = time.perf_counter()
    cache = StageCache(cache_dir) if use_cache else None
    capture_digest = capture.digest()
    values: dict[tuple[str, str], Any] = {(SOURCE, SOURCE): capture}
    digests: dict[tuple[str, str], str] = {(SOURCE, SOURCE): capture_digest}
    stage_reports = []
    warnings_all: list[str] = []
    order = pipeline.order()

    pictures: dict[str, np.ndarray] = {}  # the current stage's debug pictures, for the cache

    def debug_writer(name: str, image: np.ndarray):
        if image.dtype != np.uint8:
            image = from_float(np.asarray(image, dtype=np.float32), np.uint8)
        pictures[name] = image
        outdir.write_image(f"debug/{name}.png", image)

    for n, spec in enumerate(order, start=1):
        inputs = {slot: values[src] for slot, src in spec.inputs.items()}
        input_digests = {slot: digests[src] for slot, src in spec.inputs.items()}
        key = stage_key(plugin=spec.use, version=spec.cls.version, code=code_digest(spec.cls),
                        params=spec.params, seed=pipeline.seed, stage_id=spec.id,
                        inputs=input_digests, context=spec.cls.cache_context(spec.params))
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
            record, stage_warnings = saved.get("record", {}), saved.get("warnings", [])
            seconds = saved.get("seconds", 0.0)
            for w in stage_warnings:
                log.warning("%s: %s (cached)", spec.id, w)
        else:
            pictures.clear()
            ctx = StageContext(spec.id, spec.params, pipeline.seed,
                               progress=progress.frames,
                               debug_writer=debug_writer if debug else None)
            try:
                outputs = spec.cls().run(ctx, **inputs)
            except MemoryError:
                raise StageError(f"stage {spec.id!r} ({spec.use}) ran out of memory",
                                 pipeline.path, fix="lower its size parameters ('difftex "
                                 "plugins' lists them) or use smaller frames") from None
            seconds = time.perf_counter() - t0
            _check_outputs(spec, outputs)
            record, stage_warnings = jsonable(ctx.record), list(ctx.warnings)
            if cache:
                cache.store(key, outputs, {"record": record, "warnings": stage_warnings,
                                           "seconds": seconds})
                if debug:
                    cache.store(_debug_key(key), {"pictures": DebugPictures(dict(pictures))}, {})
        progress.stage(n, len(order), spec, time.perf_counter() - t0, cached is not None)
        stop_point(f"stage:{spec.id}")
        warnings_all.extend(f"{spec.id}: {w}" for w in stage_warnings)
        for slot, artifact in outputs.items():
            values[(spec.id, slot)] = artifact
            digests[(spec.id, slot)] = hashlib.sha256(f"{key}:{slot}".encode()).hexdigest()
        stage_reports.append({"id": spec.id, "plugin": spec.use, "params": jsonable(spec.params),
                              "seconds": round(float(seconds), 4), "cached": cached is not None,
                              "record": record})

    finals = _final_outputs(order, values)
    report = _report(pipeline, capture, finals, stage_reports, warnings_all, capture_label)
    diffuse, texture = finals.get("diffuse"), finals.get("texture")
    if diffuse is not None:
        outdir.write_image("diffuse.png", _encode_for(capture, diffuse.pixels))
    if texture is not None:
        outdir.write_image("texture.png", _encode_for(capture, texture.pixels))
    confidence = finals.get("confidence")
    if confidence is not None:
        outdir.write_image("confidence.png", from_float(confidence.pixels, np.uint8))
    details: dict = {}
    report["metrics"] = _metrics(capture, finals, details)
    if not report["metrics"]:
        del report["metrics"]
    elif details:
        report["metrics_details"] = jsonable(details)
    report["seconds_total"] = round(time.perf_counter() - started, 4)
    return report


def _check_outputs(spec: StageSpec, outputs) -> None:
    if not isinstance(outputs, dict):
        raise InternalError(f"stage {spec.use} returned {type(outputs).__name__}, not a dict")
    for slot, cls in spec.cls.outputs.items():
        if slot not in outputs:
            raise InternalError(f"stage {spec.use} did not produce its output {slot!r}")
        if isinstance(cls, type) and not isinstance(outputs[slot], cls):
            raise InternalError(f"stage {spec.use} output {slot!r} is "
                                f"{type(outputs[slot]).__name__}, not {cls.__name__}")
        if not isinstance(outputs[slot], Artifact):
            raise InternalError(f"stage {spec.use} output {slot!r} is not an Artifact")


def _final_outputs(order: list[StageSpec], values: dict) -> dict[str, Artifact]:
    """The last artifact produced for each slot name."""
    finals: dict[str, Artifact] = {}
    for spec in order:
        for slot in spec.cls.outputs:
            finals[slot] = values[(spec.id, slot)]
    return finals


def _encode_for(capture: Capture, pixels: np.ndarray) -> np.ndarray:
    """Same encoding as the frames: 8-bit stays 8-bit, 16-bit and float become 16-bit PNG."""
    dtype = np.uint8 if capture.bit_depth == 8 else np.uint16
    return from_float(np.clip(pixels, 0.0, 1.0), dtype)


def _frames_section(capture: Capture, finals: dict) -> dict:
    total = len(capture.frames)
    selection = finals.get("selection")
    alignment = finals.get("alignment")
    scores = finals.get("scores")
    selected = list(selection.indices) if isinstance(selection, Selection) else capture.usable
    if isinstance(scores, Scores):
        used = list(scores.kept)
    elif isinstance(alignment, Alignment):
        used = alignment.aligned
    else:
        used = list(selected)
    diffuse = finals.get("diffuse")
    if isinstance(diffuse, Image) and "frames_used" in diffuse.info:
        used = [int(i) for i in diffuse.info["frames_used"]]  # what the compositor really used
    dropped: dict[str, str] = {}
    selected_set, used_set = set(selected), set(used)
    for frame in capture.frames:
        i = frame.index
        if i in used_set:
            continue
        reason = None
        if isinstance(scores, Scores) and i in scores.dropped:
            reason = scores.dropped[i]
        elif isinstance(alignment, Alignment) and i in alignment.dropped:
            reason = alignment.dropped[i]
        elif i in capture.unusable:
            reason = f"unusable frame: {capture.unusable[i]}"
        elif i not in selected_set:
            reason = "not selected"
        else:
            reason = "not used by the compositor"
        dropped[str(i)] = reason
    section = {"total": total, "selected": selected, "used": used, "ncc": {},
               "homographies": {}, "dropped": dropped}
    if isinstance(scores, Scores):
        section["ncc"] = {str(k): round(float(v), 5) for k, v in sorted(scores.ncc.items())}
    if isinstance(alignment, Alignment):
        section["homographies"] = {str(k): np.asarray(h).tolist()
                                   for k, h in sorted(alignment.homographies.items())}
    return section


def _report(pipeline: Pipeline, capture: Capture, finals: dict, stages: list, warnings_all,
            capture_label) -> dict:
    import cv2

    report: dict[str, Any] = {
        "difftex_report": 1,
        "pipeline": str(pipeline.path),
        "pipeline_name": pipeline.name,
        "capture": capture_label or str(capture.root),
        "seed": pipeline.seed,
        "stages": stages,
        "frames": _frames_section(capture, finals),
    }
    quad = finals.get("quad")
    if isinstance(quad, Quad):
        report["corners"] = np.asarray(quad.corners, dtype=float).round(4).tolist()
    texture = finals.get("texture")
    if isinstance(texture, Image):
        report["texture_size"] = [int(texture.pixels.shape[1]), int(texture.pixels.shape[0])]
    device = next((s["record"].get("opencl_device") for s in stages
                   if isinstance(s.get("record"), dict) and s["record"].get("opencl_device")),
                  None)
    report["versions"] = {"difftex": __version__, "opencv": cv2.__version__,
                          "numpy": np.__version__, "python": platform.python_version(),
                          "opencl_device": device or "none (no OpenCL stage ran)"}
    if warnings_all:
        report["warnings"] = warnings_all
    return report


def _metrics(capture: Capture, finals: dict, details: dict) -> dict:
    """DESIGN.md section 4 metrics against the capture's ground truth, when it has one.

    Computed on the outputs as written (quantised like the frames), not on the float arrays."""
    if capture.truth is None:
        return {}
    from . import metrics

    diffuse, texture, quad = finals.get("diffuse"), finals.get("texture"), finals.get("quad")
    values = metrics.compute_metrics(
        truth=capture.truth,
        diffuse=_roundtrip(capture, diffuse.pixels) if isinstance(diffuse, Image) else None,
        texture=_roundtrip(capture, texture.pixels) if isinstance(texture, Image) else None,
        corners=np.asarray(quad.corners) if isinstance(quad, Quad) else None,
        reference_frame=capture.load(capture.reference), details=details)
    return {k: (v if isinstance(v, int) or v is None else round(float(v), 6))
            for k, v in values.items()}


def _roundtrip(capture: Capture, pixels: np.ndarray) -> np.ndarray:
    encoded = _encode_for(capture, pixels)
    scale = 255.0 if encoded.dtype == np.uint8 else 65535.0
    return encoded.astype(np.float32) / np.float32(scale)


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
