"""Running a suite: render its scenes, run every combination in a fresh worker process.

Why a fresh process per run: peak memory is the worker process's own high-water mark (``VmHWM``,
see :func:`peak_rss_mb`; a per-process-lifetime figure, so one process per run makes it that
run's peak; it includes the interpreter and imported libraries, reported as ``baseline_rss_mb``),
and no state (OpenCV's RNG, OpenCL contexts, caches in modules) leaks from one run into the next,
so a run gives the same answer wherever and in whatever order it is scheduled.

Scheduling: ``workers=1`` (and no scheduler) is a plain serial loop, no Dask at all. Otherwise
renders and runs are Dask tasks: on a ``LocalCluster`` of ``workers`` single-threaded workers
(default: one per CPU; in-process threads, since a task only starts its worker process and
waits), or on an existing cluster at ``scheduler``. Renders and the stage cache are shared
through the cache directory (both write atomically), and task, result and log files live in the
bench's output folder: with a remote cluster both must be on a file system its workers see.

Renders: suite scenes are turned into capture directories (in a worker process too) by the
renderer found in the ``difftex.renderers`` entry-point group under the name ``scene`` (the
simulator provides it), or by ``$DIFFTEX_RENDERER`` (``module:function``) when that is set. Its
signature is ``capture_for_scene(scene_path: str, sets: dict, cache_dir: str | None) -> str``.

The worker process is this module run as ``python -m difftex.bench.execute TASK.json``.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path

log = logging.getLogger("difftex")

RENDERERS_GROUP = "difftex.renderers"
RENDERER_ENV = "DIFFTEX_RENDERER"
RENDERER_NAME = "scene"
MARKER = ".difftex-bench"


# --------------------------------------------------------------------------- renderer


def find_renderer(name: str = RENDERER_NAME) -> Callable[[str, dict, str | None], str]:
    """The function that renders a scene file into a (cached) capture directory."""
    from difftex.errors import PluginError

    spec = os.environ.get(RENDERER_ENV)
    if spec:
        module, _, attr = spec.partition(":")
        try:
            import importlib

            return getattr(importlib.import_module(module), attr)
        except Exception as exc:
            raise PluginError(
                f"${RENDERER_ENV}={spec!r} cannot be loaded ({exc})",
                fix="set it to module:function, or unset it",
            ) from None
    for ep in metadata.entry_points(group=RENDERERS_GROUP):
        if ep.name == name:
            try:
                return ep.load()
            except Exception as exc:
                raise PluginError(
                    f"the scene renderer {ep.value!r} failed to load ({exc})",
                    fix="reinstall difftex with its simulator",
                ) from None
    raise PluginError(
        f"no scene renderer is installed (entry-point group {RENDERERS_GROUP!r})",
        fix="install difftex with its simulator, or list captures instead of scenes in the suite",
    )


def render_input(task: dict) -> dict:
    """Render one suite scene in a fresh worker process (as a Dask task or in the serial loop);
    returns ``{"input", "status": "ok", "capture", "seconds"}``, or a ``status`` of ``failed``
    (bad scene or values: ``bad_input`` true) or ``error`` with the message in ``error``."""
    result = in_worker_process(dict(task, kind="render"))
    result["input"] = task["input"]
    return result


def run_combination(task: dict) -> dict:
    """Run one combination in a fresh worker process; returns its result (never raises).

    ``task``: id, pipeline, capture, out, overrides, use_cache, cache_dir, debug, task_file,
    result_file, log_file (all paths absolute).
    """
    result = in_worker_process(dict(task, kind="run"))
    result["id"] = task["id"]
    return result


def in_worker_process(task: dict) -> dict:
    """Start ``python -m difftex.bench.execute TASK.json``, wait, and read its result file.

    A worker that dies without a result (killed, out of memory, a crash in native code) gives
    ``status: error`` with the tail of its log, so one bad run never stops the bench."""
    for key in ("task_file", "log_file"):
        Path(task[key]).parent.mkdir(parents=True, exist_ok=True)
    Path(task["task_file"]).write_text(json.dumps(task, indent=1))
    result_file = Path(task["result_file"])
    result_file.unlink(missing_ok=True)
    started = time.perf_counter()
    with open(task["log_file"], "wb") as log_stream:
        proc = subprocess.run(
            [sys.executable, "-m", "difftex.bench.execute", task["task_file"]],
            stdin=subprocess.DEVNULL,
            stdout=log_stream,
            stderr=log_stream,
            env=_worker_env(),
        )
    wall = time.perf_counter() - started
    if result_file.is_file():
        result = json.loads(result_file.read_text())
    else:
        tail = Path(task["log_file"]).read_text(errors="replace")[-2000:]
        result = {
            "status": "error",
            "error": f"worker process exited with code "
            f"{proc.returncode} and no result: {tail.strip()}",
        }
    result["exit_code"] = proc.returncode
    result["process_seconds"] = round(wall, 4)
    return result


def _worker_env() -> dict:
    env = dict(os.environ)
    env.setdefault("PYTHONHASHSEED", "0")
    return env


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MiB.

    On Linux ``VmHWM`` of /proc/self/status: the high-water mark of this process's own address
    space, which starts afresh at exec. Not ``getrusage().ru_maxrss``: Linux keeps that across
    execve, so a worker started from a big parent would report the parent's peak.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    import resource

    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # ru_maxrss is KiB on Linux, bytes on macOS
    return round(maxrss / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0), 1)


def _render_in_worker(task: dict) -> dict:
    from difftex.errors import DifftexError

    started = time.perf_counter()
    try:
        render = find_renderer()
        capture = render(task["scene"], dict(task["sets"]), task.get("cache_dir"))
    except DifftexError as exc:
        return {"status": "failed", "error": str(exc), "bad_input": True}
    except Exception as exc:
        traceback.print_exc()
        return {"status": "error", "error": f"{type(exc).__name__}: {exc}", "bad_input": False}
    return {
        "status": "ok",
        "capture": str(capture),
        "seconds": round(time.perf_counter() - started, 3),
    }


def _run_in_worker(task: dict) -> dict:
    from difftex.api import run
    from difftex.errors import DifftexError
    from difftex.runner import Progress

    result: dict = {"status": "ok", "error": None, "baseline_rss_mb": peak_rss_mb()}
    started = time.perf_counter()
    try:
        report = run(
            task["pipeline"],
            capture=task["capture"],
            out=task["out"],
            overrides=task["overrides"],
            use_cache=task["use_cache"],
            cache_dir=task.get("cache_dir"),
            overwrite=True,
            debug=task["debug"],
            progress=Progress(enabled=False),
        )
        report.pop("out", None)
        result["report"] = report
    except DifftexError as exc:
        result.update(status="failed", error=str(exc))
    except Exception as exc:
        traceback.print_exc()
        result.update(status="error", error=f"{type(exc).__name__}: {exc}")
    result["run_seconds"] = round(time.perf_counter() - started, 4)
    result["peak_rss_mb"] = peak_rss_mb()
    return result


def _worker_main(task_file: str) -> int:
    """The worker process: one task, its result written atomically where the task says."""
    task = json.loads(Path(task_file).read_text())
    result = _render_in_worker(task) if task["kind"] == "render" else _run_in_worker(task)
    target = Path(task["result_file"])
    tmp = target.with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, target)
    return 0


# --------------------------------------------------------------------------- scheduling


class SerialExecutor:
    """Runs tasks one after the other in this process (no Dask)."""

    description = "serial"
    workers = 1

    def map_unordered(self, fn: Callable[[dict], dict], tasks: list[dict]) -> Iterator[dict]:
        for task in tasks:
            yield fn(task)

    def close(self) -> None:
        pass


class DaskExecutor:
    """Runs tasks on a Dask cluster: a new LocalCluster, or the one at ``scheduler``."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            from difftex.errors import DifftexError

            raise DifftexError(
                "running on several workers needs dask.distributed",
                fix='pip install "dask[distributed]", or pass --workers 1',
            ) from None
        self.cluster = None
        if scheduler:
            self.client = Client(scheduler)
            self.description = f"dask scheduler {scheduler}"
        else:
            # Threads, not processes: each task only waits on its own worker process, and an
            # in-process cluster needs no ports and no re-import of the caller's __main__.
            n = workers or os.cpu_count() or 1
            self.cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=False,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            self.client = Client(self.cluster)
            self.description = f"dask LocalCluster, {n} workers"
        self.workers = len(self.client.scheduler_info().get("workers", {})) or workers or 1

    def map_unordered(self, fn: Callable[[dict], dict], tasks: list[dict]) -> Iterator[dict]:
        from dask.distributed import as_completed

        if not tasks:
            return
        futures = self.client.map(
            fn, tasks, pure=False, key=[f"{fn.__name__}-{t['key']}" for t in tasks]
        )
        for future in as_completed(futures):
            yield future.result()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(workers: int | None, scheduler: str | None):
    """Serial for one worker without a scheduler, Dask otherwise."""
    if scheduler is None and (workers or os.cpu_count() or 1) == 1:
        return SerialExecutor()
    return DaskExecutor(workers, scheduler)


class ProgressBar:
    """A tqdm bar on a terminal, a log line per finished task otherwise."""

    def __init__(self, total: int, desc: str, enabled: bool | None = None):
        self.tty = sys.stderr.isatty() if enabled is None else enabled
        self.total, self.done, self.desc = total, 0, desc
        self.bar = None
        if self.tty and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="run", file=sys.stderr)

    def update(self, note: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(note[:60], refresh=False)
            self.bar.update(1)
        else:
            log.info("%s [%d/%d] %s", self.desc, self.done, self.total, note)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- the suite


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """OUT may be absent, empty, or a previous bench (marker file); that one only with
    ``overwrite``. Someone else's folder is refused."""
    import shutil

    from difftex.errors import OutputError

    if out.exists() and not out.is_dir():
        raise OutputError(
            "the bench output is a file, not a folder", out, fix="choose another --out"
        )
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise OutputError(
                "the bench output folder holds files difftex did not write",
                out,
                fix="choose a new or empty --out",
            )
        if not overwrite:
            raise OutputError(
                "the bench output folder holds a previous bench",
                out,
                fix="pass --overwrite to replace it, or choose another --out",
            )
        for name in ("runs", "logs", "tasks", "plots"):
            shutil.rmtree(out / name, ignore_errors=True)
        for name in ("results.json", "results.csv", "summary.md", "report.html"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("difftex bench output\n")


def default_bench_dir(suite_name: str, base: Path | None = None) -> Path:
    base = base or Path.cwd() / "bench"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    candidate, n = base / f"{suite_name}-{stamp}", 1
    while candidate.exists():
        n += 1
        candidate = base / f"{suite_name}-{stamp}-{n}"
    return candidate


def render_inputs(
    suite, executor, out: Path, cache_dir: str | None, progress: bool | None = None
) -> dict[str, dict]:
    """Capture directory (and render seconds) of every input, rendering scenes as needed."""
    from .suite import SuiteError

    captures: dict[str, dict] = {}
    tasks = []
    for inp in suite.inputs:
        if inp.kind == "capture":
            captures[inp.name] = {"capture": str(inp.path), "seconds": 0.0}
        else:
            name = f"render-{inp.slug}"
            tasks.append(
                {
                    "key": name,
                    "input": inp.name,
                    "scene": str(inp.path),
                    "sets": dict(inp.sets),
                    "cache_dir": cache_dir,
                    "task_file": str(out / "tasks" / f"{name}.json"),
                    "result_file": str(out / "tasks" / f"{name}.result.json"),
                    "log_file": str(out / "logs" / f"{name}.log"),
                }
            )
    if tasks:
        find_renderer()  # fail before any work when no renderer is installed
    bar = ProgressBar(len(tasks), "render", progress)
    try:
        for result in executor.map_unordered(render_input, tasks):
            bar.update(result["input"])
            if result["status"] != "ok":
                inp = next(i for i in suite.inputs if i.name == result["input"])
                if result.get("bad_input"):
                    raise SuiteError(
                        f"scene {inp.name!r} cannot be rendered: {result['error']}",
                        suite.path,
                        inp.line,
                        fix="fix the scene file or its 'set:' values",
                    )
                # one scene the renderer fails on (a crash, a draw the renderer refuses) costs
                # that scene's runs, recorded as errors, not the bench
                error = (
                    f"rendering scene {inp.name!r} failed: {result['error']} "
                    f"(log: {out / 'logs' / ('render-' + inp.slug + '.log')})"
                )
                print(f"difftex: bench: {error}", file=sys.stderr)
                captures[inp.name] = {"capture": None, "seconds": 0.0, "error": error}
                continue
            captures[result["input"]] = {"capture": result["capture"], "seconds": result["seconds"]}
    finally:
        bar.close()
    return captures


def run_suite(
    suite,
    out: str | Path | None = None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    cache: bool | None = None,
    cache_dir: str | Path | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
    write_report: bool = True,
    split: str = "all",
) -> dict:
    """Run every combination of ``suite`` (a :class:`~.suite.Suite` or a suite path) into
    ``out``; returns the results dict (also written as results.json, results.csv, summary.md,
    report.html). ``cache``: reuse the stage cache (default: the suite's ``cache:``);
    ``split``: run only the family members of ``train`` or ``heldout`` (default all inputs)."""
    from .results import build_results, write_outputs
    from .suite import Suite, load_suite

    if not isinstance(suite, Suite):
        suite = load_suite(suite)
    suite = suite.select_split(split)
    out = Path(out) if out is not None else default_bench_dir(suite.name)
    prepare_out_dir(out, overwrite)
    out = out.resolve()
    use_cache = suite.cache if cache is None else cache
    if cache_dir is None:
        from difftex.cache import default_cache_dir

        cache_dir = default_cache_dir()
    cache_dir = str(Path(cache_dir).resolve())
    workers = workers or suite.workers
    started_at = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    t0 = time.perf_counter()
    executor = make_executor(workers, scheduler)
    try:
        captures = render_inputs(suite, executor, out, cache_dir, progress)
        combos = suite.combinations()
        by_id: dict[str, dict] = {
            c.id: {"status": "error", "error": captures[c.input.name]["error"]}
            for c in combos
            if captures[c.input.name]["capture"] is None
        }
        tasks = [
            _run_task(c, captures, out, use_cache, cache_dir, suite.debug)
            for c in combos
            if c.id not in by_id
        ]
        bar = ProgressBar(len(tasks), "bench", progress)
        try:
            for result in executor.map_unordered(run_combination, tasks):
                by_id[result["id"]] = result
                bar.update(f"{result['id']}: {result['status']}")
        finally:
            bar.close()
        description = executor.description
        n_workers = executor.workers
    finally:
        executor.close()
    settings = {
        "executor": description,
        "workers": n_workers,
        "scheduler": scheduler,
        "cache": use_cache,
        "cache_dir": cache_dir,
        "debug": suite.debug,
        "frames_param": suite.frames_param,
        "split": split,
    }
    results = build_results(
        suite, combos, by_id, captures, out, settings, started_at, time.perf_counter() - t0
    )
    if write_report:
        write_outputs(results, out)
    else:
        from .results import write_results_json

        write_results_json(results, out / "results.json")
    return results


def _run_task(
    combo, captures: dict, out: Path, use_cache: bool, cache_dir: str, debug: bool
) -> dict:
    return {
        "key": combo.id,
        "id": combo.id,
        "pipeline": str(combo.pipeline.path),
        "capture": captures[combo.input.name]["capture"],
        "out": str(out / "runs" / combo.id),
        "overrides": combo.overrides,
        "use_cache": use_cache,
        "cache_dir": cache_dir,
        "debug": debug,
        "task_file": str(out / "tasks" / f"{combo.id}.json"),
        "result_file": str(out / "tasks" / f"{combo.id}.result.json"),
        "log_file": str(out / "logs" / f"{combo.id}.log"),
    }


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1]))
