"""``difftex bench``: run a suite, compare results (docs/bench.md).

Exit codes: 0 done, 2 bad input, 1 internal error, 3 the suite's ``expect:`` bounds were not
all met (or, with ``--fail-on-worse``, a comparison found something worse).
"""

from __future__ import annotations

import argparse
import sys

EXIT_EXPECTATIONS = 3


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench",
        help="run a benchmark suite against ground truth, or compare two results",
        description="Run every scene x pipeline x frame-count combination of SUITE.yaml and "
        "write results.json, results.csv, summary.md and report.html into OUT; "
        "or compare results files (--compare OLD [NEW]).",
    )
    p.add_argument("suite", nargs="?", help="suite YAML file (difftex_suite: 1)")
    p.add_argument(
        "--out",
        dest="bench_out",
        metavar="DIR",
        help="output folder (default: bench/<suite>-<time>)",
    )
    p.add_argument(
        "--workers",
        dest="bench_workers",
        type=_positive,
        metavar="N",
        help="parallel runs; 1 = plain serial loop without Dask (default: the "
        "suite's 'workers:', else one per CPU on a Dask LocalCluster)",
    )
    p.add_argument(
        "--scheduler",
        dest="bench_scheduler",
        metavar="ADDRESS",
        help="run on an existing Dask cluster (e.g. tcp://host:8786); the cache "
        "folder must be shared with its workers",
    )
    p.add_argument(
        "--split",
        dest="bench_split",
        choices=("train", "heldout", "all"),
        default="all",
        help="run only the train or the held-out members of the suite's scene families "
        "(default all: every input)",
    )
    p.add_argument(
        "--no-cache",
        dest="bench_no_cache",
        action="store_true",
        help="recompute every stage (fresh timings); renders stay cached",
    )
    p.add_argument(
        "--cache-dir",
        dest="bench_cache_dir",
        metavar="DIR",
        help="cache folder for renders and stages (default $DIFFTEX_CACHE_DIR or ~/.cache/difftex)",
    )
    p.add_argument(
        "--overwrite",
        dest="bench_overwrite",
        action="store_true",
        help="replace a previous bench in OUT",
    )
    p.add_argument(
        "--compare",
        dest="bench_compare",
        nargs="+",
        metavar="RESULTS",
        help="OLD results.json: compare the new run with it; or OLD NEW without a "
        "suite: compare two results files",
    )
    p.add_argument(
        "--threshold",
        dest="bench_threshold",
        type=float,
        default=None,
        help="relative change that counts (default 0.05)",
    )
    p.add_argument(
        "--min-abs",
        dest="bench_min_abs",
        type=float,
        default=None,
        help="absolute change that counts at least (default 0.01)",
    )
    p.add_argument(
        "--timings",
        dest="bench_timings",
        action="store_true",
        help="also compare seconds and peak memory (threshold 0.25)",
    )
    p.add_argument(
        "--fail-on-worse",
        dest="bench_fail_on_worse",
        action="store_true",
        help="exit with code 3 when the comparison finds anything worse",
    )
    p.set_defaults(func=run_command)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def run_command(args) -> int:
    from difftex.errors import DifftexError

    from .compare import DEFAULT_MIN_ABS, DEFAULT_THRESHOLD, compare_results, format_comparison
    from .results import load_results

    compare = args.bench_compare or []
    if len(compare) > 2:
        raise DifftexError(
            "--compare takes OLD or OLD NEW",
            "--compare",
            fix="pass one results file (with a suite) or two",
        )
    if args.suite is None and len(compare) != 2:
        raise DifftexError(
            "nothing to do: no suite to run and no two results to compare",
            "difftex bench",
            fix="pass SUITE.yaml, or --compare OLD NEW",
        )
    if args.suite is not None and len(compare) == 2:
        raise DifftexError(
            "--compare OLD NEW compares two files; it takes no suite",
            args.suite,
            fix="drop the suite, or pass only --compare OLD",
        )
    old = load_results(compare[0]) if compare else None
    code = 0
    if args.suite is not None:
        new, code = _run(args)
        new_name = new["out"]
    else:
        new, new_name = load_results(compare[1]), compare[1]
    if old is not None:
        cmp = compare_results(
            old,
            new,
            threshold=DEFAULT_THRESHOLD if args.bench_threshold is None else args.bench_threshold,
            min_abs=DEFAULT_MIN_ABS if args.bench_min_abs is None else args.bench_min_abs,
            resources=args.bench_timings,
        )
        print("\n".join(format_comparison(cmp, compare[0], new_name)))
        if cmp["worse"] and args.bench_fail_on_worse:
            code = EXIT_EXPECTATIONS
    return code


def _run(args) -> tuple[dict, int]:
    from difftex.console import note, progress_enabled

    from .execute import run_suite
    from .suite import load_suite

    suite = load_suite(args.suite)
    results = run_suite(
        suite,
        args.bench_out,
        workers=args.bench_workers,
        scheduler=args.bench_scheduler,
        cache=False if args.bench_no_cache else None,
        cache_dir=args.bench_cache_dir,
        overwrite=args.bench_overwrite,
        progress=progress_enabled(),
        split=args.bench_split,
    )
    runs = results["runs"]
    ok = sum(r["status"] == "ok" for r in runs)
    checks = results["checks"]
    met = sum(c["ok"] for c in checks)
    tail = f"; expectations {met} of {len(checks)} met" if checks else ""
    note(
        f"bench {results['name']}: {len(runs)} runs ({ok} ok) in "
        f"{results['seconds']:.0f} s; wrote {results['out']}/summary.md and report.html{tail}"
    )
    # an unmet expectation is why the exit status is 3: said even under -q, like an error
    for c in checks:
        if not c["ok"]:
            print(
                f"difftex: expectation not met: {c['id']}: {c['metric']} {c['bound']} "
                f"{c['limit']}, got {c['value']}" + (f" ({c['note']})" if c["note"] else ""),
                file=sys.stderr,
            )
    return results, (EXIT_EXPECTATIONS if met < len(checks) else 0)
