"""Lifecycle hooks of a run: progress, test stop points and anything else that watches a run.

The runner calls the hooks at fixed points and does nothing else for them, so what is shown to
a user, or where a test freezes a run, stays out of the execution loop (the pattern of kedro's
hook manager). A hook implements any subset of :class:`RunHooks`; a missing method is a no-op.
:class:`NullHooks` is the default, :class:`HookManager` fans one call out to several hooks.

Points, in order::

    before_run(pipeline, total)        the output directory is claimed
    frames(items, total, desc)         wraps a stage's per-frame loop (ctx.progress)
    after_stage(index, total, spec, seconds, cached)   a stage is computed (and cached) or reused
    reporting(report, outdir, capture)  every picture is staged, report.json not yet: a hook may
                                       read the report (warnings included) and stage more files
                                       through ``outdir.write_bytes`` (recorded in ``outputs``;
                                       difftex.report_html writes report.html here)
    before_commit()                    every file is staged, none moved into OUT
    before_report()                    the pictures are in OUT, report.json is not
    after_run()                        always, last (success or not)
"""

from __future__ import annotations

import logging
import os
import signal
import sys
from collections.abc import Iterable, Iterator
from typing import Any, Protocol

log = logging.getLogger("difftex")

#: environment variable read by :meth:`StopPoints.from_env` (installed by the CLI only)
STOP_ENV = "DIFFTEX_TEST_STOP_AT"

POINTS = (
    "before_run",
    "frames",
    "after_stage",
    "reporting",
    "before_commit",
    "before_report",
    "after_run",
)


class RunHooks(Protocol):
    """What a hook may implement (every method optional)."""

    def before_run(self, pipeline: Any, total: int) -> None: ...

    def frames(self, items: Iterable, total: int | None, desc: str) -> Iterator: ...

    def after_stage(
        self, index: int, total: int, spec: Any, seconds: float, cached: bool
    ) -> None: ...

    def reporting(self, report: dict, outdir: Any, capture: Any) -> None: ...

    def before_commit(self) -> None: ...

    def before_report(self) -> None: ...

    def after_run(self) -> None: ...


class NullHooks:
    """Does nothing at every point: a run without hooks."""

    def before_run(self, pipeline, total):
        pass

    def frames(self, items, total, desc):
        yield from items

    def after_stage(self, index, total, spec, seconds, cached):
        pass

    def reporting(self, report, outdir, capture):
        pass

    def before_commit(self):
        pass

    def before_report(self):
        pass

    def after_run(self):
        pass


class HookManager(NullHooks):
    """Calls each hook in turn; ``frames`` wrappers nest, the first hook outermost.

    ``after_run`` reaches every hook even when one raises (the first error is raised after),
    so a progress bar is closed whatever a later hook does."""

    def __init__(self, hooks: Iterable[Any] = ()):
        self.hooks = [h for h in hooks if h is not None]

    def _each(self, point: str, *args) -> None:
        for hook in self.hooks:
            method = getattr(hook, point, None)
            if method is not None:
                method(*args)

    def before_run(self, pipeline, total):
        self._each("before_run", pipeline, total)

    def frames(self, items, total, desc):
        for hook in reversed(self.hooks):
            method = getattr(hook, "frames", None)
            if method is not None:
                items = method(items, total, desc)
        yield from items

    def after_stage(self, index, total, spec, seconds, cached):
        self._each("after_stage", index, total, spec, seconds, cached)

    def reporting(self, report, outdir, capture):
        self._each("reporting", report, outdir, capture)

    def before_commit(self):
        self._each("before_commit")

    def before_report(self):
        self._each("before_report")

    def after_run(self):
        first: BaseException | None = None
        for hook in self.hooks:
            method = getattr(hook, "after_run", None)
            try:
                if method is not None:
                    method()
            except BaseException as exc:  # noqa: BLE001 - re-raised below, after the others
                first = first or exc
        if first is not None:
            raise first


def as_hooks(hooks: Any = None) -> HookManager:
    """One manager from None, a hook, or an iterable of hooks."""
    if hooks is None:
        return HookManager()
    if isinstance(hooks, HookManager):
        return hooks
    if isinstance(hooks, (list, tuple)):
        return HookManager(hooks)
    return HookManager([hooks])


class Progress(NullHooks):
    """Per-stage and per-frame progress: tqdm bars on a terminal, plain log lines otherwise."""

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if enabled is None else enabled
        self._bar = None

    def before_run(self, pipeline, total: int) -> None:
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, desc="difftex", unit="stage", file=self.stream, position=0, leave=True
            )

    def after_run(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def frames(self, items: Iterable, total: int | None, desc: str):
        if self.tty:
            from tqdm import tqdm

            yield from tqdm(
                items,
                total=total,
                desc=f"  {desc}",
                leave=False,
                unit="frame",
                file=self.stream,
                position=1,
            )
            return
        count = 0
        for item in items:
            count += 1
            yield item
        log.debug("%s: %d items", desc, count)

    def after_stage(self, index: int, total: int, spec, seconds: float, cached: bool):
        note = "cached" if cached else f"{seconds:.2f} s"
        if self._bar is not None:
            self._bar.set_postfix_str(f"{spec.id} ({spec.use}) {note}")
            self._bar.update(1)
            log.debug("[%d/%d] %s (%s): %s", index, total, spec.id, spec.use, note)
        else:
            log.info("[%d/%d] %s (%s): %s", index, total, spec.id, spec.use, note)


class StopPoints(NullHooks):
    """Test hook (tests/test_interrupted_runs.py): at the point named ``at`` ("stage:ID" after
    that stage, "commit" before the outputs move into OUT, "commit:report" just before
    report.json does) say so on stderr and stop this process with SIGSTOP, so a test can kill
    or resume it at exactly that point (POSIX only; elsewhere no effect)."""

    def __init__(self, at: str):
        self.at = at

    @classmethod
    def from_env(cls) -> StopPoints | None:
        """The hook ``$DIFFTEX_TEST_STOP_AT`` asks for, or None when it is unset."""
        at = os.environ.get(STOP_ENV)
        return cls(at) if at else None

    def _point(self, name: str) -> None:
        if name == self.at and hasattr(signal, "SIGSTOP"):
            sys.stderr.write(f"difftex: stopped at {name} ({STOP_ENV})\n")
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGSTOP)

    def after_stage(self, index, total, spec, seconds, cached):
        self._point(f"stage:{spec.id}")

    def before_commit(self):
        self._point("commit")

    def before_report(self):
        self._point("commit:report")
