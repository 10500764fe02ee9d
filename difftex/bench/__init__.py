"""Ground-truth benchmark suites: ``difftex bench SUITE.yaml`` (docs/bench.md).

A suite names inputs (simulated scenes, rendered and cached, or existing capture directories),
pipelines (files plus ``--set`` variants) and optional frame counts; every combination is run in
a fresh worker process, and the results are written as results.json / results.csv, summary.md
and a self-contained report.html.

Modules: :mod:`.suite` (loading and validation), :mod:`.execute` (renders, worker processes,
serial or Dask scheduling), :mod:`.results` (rows, files), :mod:`.summary` (Markdown tables),
:mod:`.plots` (matplotlib figures), :mod:`.html` (the report page), :mod:`.compare` (old vs new),
:mod:`.cli` (the subcommand). Submodules are imported lazily so that ``python -m
difftex.bench.execute`` (the worker) stays light.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "load_suite": "suite",
    "Suite": "suite",
    "SuiteError": "suite",
    "run_suite": "execute",
    "find_renderer": "execute",
    "load_results": "results",
    "compare_results": "compare",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(name)
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
