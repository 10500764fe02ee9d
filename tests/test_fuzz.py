"""Fuzzing every YAML file a user writes: capture.yaml, pipelines, scenes and suites.

The contract (docs/reliability.md): whatever the file holds, ``difftex`` ends with exit 0, or
exit 2 and one line ``difftex: error: FILE...: what; fix``; never another exit code, never a
traceback, never a write outside OUT (the stage cache excepted). Generated cases mutate valid
files (deleted, extra and retyped keys, hostile values: huge numbers, NaN, unicode, NUL,
paths with '..' or absolute, deep containers) and their text (duplicated lines, python tags,
truncation, tabs, BOM, CRLF); a fixed list covers the constructs a mutator rarely builds
(aliases that expand exponentially, recursive aliases, merge keys, 5000-deep nesting, FIFOs,
/dev/zero, symlinks that leave the capture). Most cases run in-process through
:func:`difftex.cli.main`; a few through a subprocess.

Hypothesis runs derandomized, bounded for CI (about 500 cases, well under a minute); set
``DIFFTEX_FUZZ_EXAMPLES=N`` for N examples per generated test (and fresh randomness).
Scene and suite validators are called through ``difftex validate`` with their entry points
added when the installed distribution does not declare them yet.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

import pytest
import yaml
from fuzz_support import CASES, PEAKS, REPO, TINY_PIPELINE, Sandbox, invoke, tiny_truth
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

from difftex.outdir import RUN_DIRS, RUN_FILES
from difftex.validate import VALIDATORS_GROUP

set_hypothesis_home_dir(str(Path(tempfile.gettempdir()) / "difftex-hypothesis"))  # not the repo
pytestmark = (
    pytest.mark.slow
)  # ~500 generated cases, about 2 minutes: not in the quick run (-m "not slow")
EXAMPLES = int(os.environ.get("DIFFTEX_FUZZ_EXAMPLES", "0") or 0)
#: validators the simulator and the bench provide (entry points they are to declare)
VALIDATOR_ENTRY_POINTS = {
    "difftex_scene": "difftex.simulator.scene:validate_scene_file",
    "difftex_suite": "difftex.bench.suite:validate_file",
}


def fuzz(default: int):
    return settings(
        max_examples=EXAMPLES or default,
        deadline=None,
        derandomize=not EXAMPLES,
        database=None,
        print_blob=True,
        suppress_health_check=[
            HealthCheck.function_scoped_fixture,
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.filter_too_much,
        ],
    )


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    box = Sandbox(tmp_path_factory.mktemp("fuzz"))
    real_entry_points = metadata.entry_points

    def entry_points(**kwargs):
        eps = real_entry_points(**kwargs)
        if kwargs.get("group") != VALIDATORS_GROUP:
            return eps
        have = {ep.name for ep in eps}
        extra = [
            metadata.EntryPoint(name, value, VALIDATORS_GROUP)
            for name, value in VALIDATOR_ENTRY_POINTS.items()
            if name not in have
        ]
        return metadata.EntryPoints(list(eps) + extra)

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DIFFTEX_CACHE_DIR", str(box.cache))
        mp.chdir(box.root / "cwd")
        mp.setattr(metadata, "entry_points", entry_points)
        yield box
    print(f"\nfuzz cases run: {sum(CASES.values())} ({dict(sorted(CASES.items()))})")


# --------------------------------------------------------------------------- the contract


def check_contract(
    box: Sandbox, argv: list[str], kind: str, out: Path | None = None, names: tuple[str, ...] = ()
) -> int:
    """Run ``difftex ARGV`` in-process and assert the contract; returns the exit code."""
    before = box.snapshot()
    rc, stdout, stderr = invoke(argv)
    CASES[kind] += 1
    after = box.snapshot()
    detail = (
        f"difftex {' '.join(map(repr, argv))}\nstdout: {stdout[-500:]}\nstderr: {stderr[-2000:]}"
    )
    assert rc in (0, 2), detail
    assert "Traceback" not in stderr and "internal error" not in stderr, detail
    assert after == before, (
        f"files changed outside OUT: "
        f"{sorted(set(after.items()) ^ set(before.items()))[:6]}\n{detail}"
    )
    if rc == 2:
        lines = [line for line in stderr.splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("difftex: error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], detail
        wanted = names or (str(box.root),)
        assert any(name in errors[0] for name in wanted), detail
        if out is not None and out.exists():
            assert not [p for p in out.rglob("*") if p.is_file()], (
                f"a failed run left files in OUT\n{detail}"
            )
    elif out is not None:
        report = json.loads((out / "report.json").read_text())
        assert report["difftex_report"] == 1, detail
        # only the run files difftex declares (and its debug folder), nothing else
        assert set(p.name for p in out.iterdir()) <= {*RUN_FILES, *RUN_DIRS}, detail
    return rc


# --------------------------------------------------------------------------- strategies

HOSTILE_STRINGS = [
    "",
    " ",
    "\t",
    "\0",
    "nul\0byte",
    "\ud800",
    "\udcff.png",
    "ünïcødé 🎨",
    "../../outside/secret.png",
    "../outside/victim.txt",
    "/etc/passwd",
    "/dev/zero",
    "frames/../../outside/secret.png",
    "C:\\frames\\0001.png",
    "~/x.png",
    "frames//0001.png",
    "frames/./0001.png",
    "frames",
    "frames/",
    "a" * 5000 + ".png",
    "1e308",
    ".nan",
    "yes",
    "null",
    "*anchor",
    "&a b",
    "%s%s%n",
    "{{ 7*7 }}",
    "$(touch PWNED)",
    "frames/0001.png\n",
    "selector.hemisphere",
    "matcher.sift",
    "compositor.min",
]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1, 2**31, 2**63, 10**30, -(10**30)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e308, -1e308, 5e-324, float("nan"), float("inf")]),
    st.text(max_size=12),
    st.sampled_from(HOSTILE_STRINGS),
)
hostile = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.text(max_size=6) | st.integers(), inner, max_size=4),
    ),
    max_leaves=12,
)


def deep(levels: int):
    value = 1
    for _ in range(levels):
        value = [value]
    return value


def all_paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from all_paths(value, prefix + (key,))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            yield from all_paths(value, prefix + (i,))


def at(doc, path):
    for key in path:
        doc = doc[key]
    return doc


@st.composite
def mutated_doc(draw, base):
    """``base`` with one to three structural mutations."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(all_paths(doc))
        path = draw(st.sampled_from(paths))
        op = draw(
            st.sampled_from(
                ["replace", "replace", "delete", "extra_key", "wrap", "duplicate", "deep"]
            )
        )
        if not path:
            if op in ("replace", "wrap", "deep"):
                doc = draw(hostile) if op == "replace" else [doc] if op == "wrap" else deep(60)
            elif op == "extra_key" and isinstance(doc, dict):
                doc[draw(st.text(max_size=8) | st.sampled_from(["difftex_scene", "frames"]))] = (
                    draw(hostile)
                )
            continue
        parent, key = at(doc, path[:-1]), path[-1]
        if op == "replace":
            parent[key] = draw(hostile)
        elif op == "delete":
            del parent[key]
        elif op == "extra_key":
            target = parent[key] if isinstance(parent[key], dict) else parent
            if isinstance(target, dict):
                target[draw(st.text(max_size=8))] = draw(hostile)
        elif op == "wrap":
            parent[key] = draw(st.sampled_from([[parent[key]], {"value": parent[key]}]))
        elif op == "duplicate" and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
        elif op == "deep":
            parent[key] = deep(draw(st.integers(20, 120)))
    return doc


@st.composite
def mutated_text(draw, text):
    """Text-level mutations a structural one cannot express (duplicate keys, tags, ...)."""
    lines = text.splitlines(keepends=True) or ["\n"]
    op = draw(
        st.sampled_from(
            [
                "none",
                "none",
                "none",
                "dup_line",
                "truncate",
                "tab",
                "tag",
                "bom",
                "crlf",
                "alias",
                "insert_char",
            ]
        )
    )
    i = draw(st.integers(0, len(lines) - 1))
    if op == "dup_line":
        lines.insert(i, lines[i])
    elif op == "truncate":
        return text[: draw(st.integers(0, len(text)))]
    elif op == "tab":
        lines[i] = "\t" + lines[i]
    elif op == "tag":
        key = lines[i].split(":", 1)[0] if ":" in lines[i] else "x"
        tag = draw(
            st.sampled_from(
                [
                    "!!python/object/apply:os.system ['touch PWNED']",
                    "!!python/name:os.system",
                    "!!binary aGk=",
                    "!!set {a}",
                    "!!timestamp 2001-12-14",
                    "!custom 3",
                ]
            )
        )
        lines[i] = f"{key}: {tag}\n"
    elif op == "bom":
        return "\ufeff" + text
    elif op == "crlf":
        return text.replace("\n", "\r\n")
    elif op == "alias":
        lines.insert(0, "x_anchor: &x [1, 2, 3]\n")
        key = lines[i].split(":", 1)[0] if ":" in lines[i] else "y"
        lines[i] = f"{key}: *x\n"
    elif op == "insert_char":
        char = draw(
            st.sampled_from(
                ["\0", "\x07", "\ufffe", "'", '"', "[", "{", "&", "*", "%", "@", "`", "|", ">", "!"]
            )
        )
        pos = draw(st.integers(0, len(lines[i])))
        lines[i] = lines[i][:pos] + char + lines[i][pos:]
    return "".join(lines)


def dump(doc) -> str:
    try:
        return yaml.safe_dump(doc, allow_unicode=True, sort_keys=False, width=10**6)
    except (yaml.YAMLError, RecursionError, TypeError, ValueError):
        return "difftex_capture: 1\n"


def load_plain(path: Path):
    return yaml.safe_load(path.read_text())


# --------------------------------------------------------------------------- generated cases


def test_capture_yaml_mutations_run_or_refuse(sandbox):
    base = load_plain(sandbox.cap / "capture.yaml")

    @fuzz(120)
    @given(st.data())
    def case(data):
        text = data.draw(mutated_text(dump(data.draw(mutated_doc(base)))))
        (sandbox.cap / "capture.yaml").write_text(text, encoding="utf-8", errors="surrogatepass")
        if data.draw(st.booleans()):
            check_contract(sandbox, ["validate", str(sandbox.cap / "capture.yaml")], "capture")
        else:
            out = sandbox.fresh_out()
            check_contract(
                sandbox,
                sandbox.run_argv(out, "--no-cache", "--no-debug"),
                "capture-run",
                out,
            )

    try:
        case()
    finally:
        (sandbox.cap / "capture.yaml").write_text(sandbox.capture_text)


def test_truth_yaml_mutations_run_or_refuse(sandbox):
    """ground_truth/truth.yaml is read by every run of a simulated capture (metrics)."""
    truth_dir = sandbox.cap / "ground_truth"
    truth_dir.mkdir()
    shutil.copy(sandbox.cap / "frames" / "0000.png", truth_dir / "diffuse_reference.png")
    shutil.copy(sandbox.cap / "frames" / "0000.png", truth_dir / "diffuse_texture.png")
    base = tiny_truth(sandbox)
    (truth_dir / "truth.yaml").write_text(yaml.safe_dump(base))
    out = sandbox.fresh_out()
    assert (
        check_contract(
            sandbox,
            sandbox.run_argv(out, "--no-cache", "--no-debug"),
            "truth-run",
            out,
        )
        == 0
    )
    assert "diffuse_mse" in json.loads((out / "report.json").read_text())["metrics"]

    @fuzz(60)
    @given(st.data())
    def case(data):
        text = data.draw(mutated_text(dump(data.draw(mutated_doc(base)))))
        (truth_dir / "truth.yaml").write_text(text, encoding="utf-8", errors="surrogatepass")
        if data.draw(st.booleans()):
            check_contract(sandbox, ["validate", str(truth_dir / "truth.yaml")], "truth")
        else:
            out = sandbox.fresh_out()
            check_contract(
                sandbox,
                sandbox.run_argv(out, "--no-cache", "--no-debug"),
                "truth-run",
                out,
            )

    try:
        case()
        for name in ("/dev/zero", "../../outside/secret.png", "../frames/0001.png", "fifo.png"):
            if name == "fifo.png":
                os.mkfifo(truth_dir / name)
            (truth_dir / "truth.yaml").write_text(
                yaml.safe_dump({**base, "diffuse_reference": name})
            )
            out = sandbox.fresh_out()
            assert (
                check_contract(
                    sandbox,
                    sandbox.run_argv(out, "--no-cache", "--no-debug"),
                    "truth-run",
                    out,
                )
                == 0
            )
            has_metric = "diffuse_mse" in json.loads((out / "report.json").read_text()).get(
                "metrics", {}
            )
            assert has_metric == (name == "../frames/0001.png"), name
    finally:
        shutil.rmtree(truth_dir)


def test_pipeline_mutations_validate(sandbox):
    bases = [load_plain(sandbox.root / "pipelines" / f"{n}.yaml") for n in ("tiny", "default")]

    @fuzz(120)
    @given(st.data())
    def case(data):
        base = data.draw(st.sampled_from(bases))
        text = data.draw(mutated_text(dump(data.draw(mutated_doc(base)))))
        path = sandbox.work_file("pipeline.yaml", text)
        check_contract(sandbox, ["validate", str(path)], "pipeline")

    case()


def test_set_overrides_are_checked(sandbox):
    """``--set`` values go through the pipeline's checks; the run then stops at a missing
    capture, so only the override handling is exercised."""
    keys = st.sampled_from(
        [
            "select.count",
            "align.working_size",
            "score.threshold",
            "score.fraction",
            "composite.nope",
            "nope.count",
            "seed",
            "select",
            "",
            ".",
            "select.",
            "select.count.extra",
        ]
    )

    @fuzz(60)
    @given(
        keys,
        st.text(max_size=20)
        | st.sampled_from(
            [
                "99999999999999999999",
                "-1",
                ".nan",
                "1e308",
                "[1, 2]",
                "{a: 1}",
                "!!python/name:os",
                "&a [*a]",
                "'unterminated",
                "null",
                "~",
                "0x10",
                "1_000",
            ]
        ),
    )
    def case(key, value):
        missing = sandbox.root / "no-such-capture"
        check_contract(
            sandbox,
            [
                "run",
                str(sandbox.pipeline),
                "--capture",
                str(missing),
                "--out",
                str(sandbox.fresh_out()),
                "--set",
                f"{key}={value}",
            ],
            "set",
            names=(str(sandbox.root), "--set"),
        )

    case()


def test_scene_mutations_validate(sandbox):
    base = load_plain(sandbox.root / "scenes" / "studio.yaml")

    @fuzz(100)
    @given(st.data())
    def case(data):
        text = data.draw(mutated_text(dump(data.draw(mutated_doc(base)))))
        path = sandbox.root / "scenes" / "fuzzed.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        check_contract(sandbox, ["validate", str(path)], "scene")

    case()


def test_suite_mutations_validate(sandbox):
    base = load_plain(sandbox.root / "suites" / "quick.yaml")

    @fuzz(100)
    @given(st.data())
    def case(data):
        text = data.draw(mutated_text(dump(data.draw(mutated_doc(base)))))
        path = sandbox.root / "suites" / "fuzzed.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        check_contract(sandbox, ["validate", str(path)], "suite")

    case()


def test_arbitrary_bytes_validate(sandbox):
    heads = st.sampled_from(
        [
            b"",
            b"difftex_pipeline: 1\n",
            b"difftex_capture: 1\n",
            b"difftex_scene: 1\n",
            b"difftex_suite: 1\n",
            b"difftex_truth: 1\n",
        ]
    )

    @fuzz(80)
    @given(
        heads,
        st.binary(max_size=200)
        | st.text(max_size=200).map(lambda t: t.encode("utf-8", "surrogatepass")),
    )
    def case(head, body):
        path = sandbox.work_file("capture.yaml", head + body)
        check_contract(sandbox, ["validate", str(path)], "bytes")

    case()


# --------------------------------------------------------------------------- fixed cases


def laughs(levels: int = 9) -> str:
    """A flow list whose aliases expand to 10**levels items (a few hundred bytes of YAML)."""
    parts = ["&a0 [q, q, q, q, q, q, q, q, q, q]"] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, levels)
    ]
    return "[" + ", ".join(parts) + "]"


def hostile_documents(box: Sandbox) -> dict[str, str]:
    capture = box.capture_text
    pipeline = TINY_PIPELINE
    return {
        "capture-python-object": "difftex_capture: !!python/object/apply:os.system "
        "['touch PWNED']\nframes: []\n",
        "capture-python-name": capture.replace(
            "reference: 0", "reference: !!python/name:os.getcwd"
        ),
        "capture-python-new": "!!python/object/new:subprocess.Popen [['touch', 'PWNED']]\n",
        "capture-laughs-metadata": capture + f"metadata: {laughs()}\n",
        "capture-laughs-frames": f"difftex_capture: 1\nframes: {laughs()}\n",
        "capture-recursive-alias": capture + "metadata: &m {again: *m}\n",
        "capture-merge-key": capture.replace(
            "frames:\n",
            "frames:\n- &f0 {image: frames/0000.png, time: 0.0}\n- <<: *f0\n  "
            "image: frames/0001.png\n",
            1,
        ),
        "capture-merge-not-mapping": capture + "metadata: {<<: [1, 2]}\n",
        "capture-duplicate-key": capture + "reference: 1\n",
        "capture-duplicate-nested": capture.replace("fx: 80.0", "fx: 80.0, fx: 81.0"),
        "capture-deep-list": "difftex_capture: 1\nframes: " + "[" * 5000 + "]" * 5000 + "\n",
        "capture-deep-map": "difftex_capture: 1\nmetadata: " + "{a: " * 3000 + "1" + "}" * 3000,
        "capture-metadata-200-deep": capture + "metadata: " + "{a: " * 200 + "1" + "}" * 200 + "\n",
        "capture-huge-reference": capture.replace("reference: 0", "reference: " + "9" * 400),
        "capture-float-reference": capture.replace("reference: 0", "reference: 0.0"),
        "capture-nan-focal": capture.replace("fx: 80.0", "fx: .nan"),
        "capture-inf-time": capture.replace("time: 0.5", "time: .inf"),
        "capture-zero-quaternion": capture.replace("- 1.0\n", "- 0.0\n", 1),
        "capture-multi-document": capture + "---\n" + capture,
        "capture-tab-indent": capture.replace("  width", "\twidth"),
        "capture-bom-crlf": "\ufeff" + capture.replace("\n", "\r\n"),
        "capture-nul-char": capture.replace("difftex_capture", "difftex\0capture"),
        "capture-long-line": capture + "metadata: {note: '" + "x" * 200_000 + "'}\n",
        "capture-unicode-keys": capture + "metadata: {ключ: значение, 🎨: 1}\n",
        "capture-version-2": capture.replace("difftex_capture: 1", "difftex_capture: 2"),
        "capture-version-bool": capture.replace("difftex_capture: 1", "difftex_capture: true"),
        "pipeline-python-tag": pipeline.replace("name: tiny", "name: !!python/object:os.system"),
        "pipeline-laughs-param": pipeline.replace(
            "{working_size: 64}", "{working_size: " + laughs() + "}"
        ),
        "pipeline-laughs-description": pipeline + f"description: {laughs()}\n",
        "pipeline-recursive-param": pipeline.replace(
            "{working_size: 64}", "{working_size: &w [*w]}"
        ),
        "pipeline-merge-stages": pipeline.replace(
            "  - id: score\n    use: scorer.ncc\n    with: {working_size: 32}\n",
            "  - &sc {id: score, use: scorer.ncc, with: {working_size: 32}}\n",
        ),
        "pipeline-duplicate-stage-key": pipeline.replace(
            "use: selector.hemisphere", "use: selector.hemisphere\n    use: selector.all"
        ),
        "pipeline-huge-int-param": pipeline.replace(
            "working_size: 64", "working_size: " + "9" * 30
        ),
        "pipeline-nan-param": pipeline.replace("working_size: 32", "working_size: .nan"),
        "pipeline-seed-negative": pipeline.replace("seed: 0", "seed: -1"),
        "pipeline-deep": "difftex_pipeline: 1\nstages: " + "[" * 5000 + "]" * 5000,
        "pipeline-unknown-plugin-unicode": pipeline.replace("matcher.sift", "matcher.sïft"),
        "pipeline-cycle": pipeline.replace(
            "use: scorer.ncc", "use: scorer.ncc\n    inputs: {alignment: composite}"
        ),
        "scene-python-tag": "difftex_scene: 1\nname: !!python/object/apply:os.system ['x']\n",
        "scene-laughs": (REPO / "scenes" / "studio.yaml").read_text() + f"extra: {laughs()}\n",
        "scene-laughs-value": (REPO / "scenes" / "studio.yaml")
        .read_text()
        .replace("frames: 30", f"frames: {laughs()}"),
        "scene-huge-size": (REPO / "scenes" / "studio.yaml")
        .read_text()
        .replace("width: 640", "width: " + "9" * 40),
        "scene-nan": (REPO / "scenes" / "studio.yaml")
        .read_text()
        .replace("fov_deg: 66", "fov_deg: .nan"),
        "scene-deep": "difftex_scene: 1\nmaterial: " + "{a: " * 3000 + "1" + "}" * 3000,
        "suite-python-tag": "difftex_suite: 1\npipelines: !!python/name:os.system\n",
        "suite-laughs": (REPO / "suites" / "quick.yaml").read_text() + f"description: {laughs()}\n",
        "suite-absolute-scene": "difftex_suite: 1\nscenes: [/etc/passwd]\n"
        "pipelines: [../pipelines/tiny.yaml]\n",
        "suite-dotdot-glob": "difftex_suite: 1\nscenes: [{glob: '../../*.yaml'}]\n"
        "pipelines: [../pipelines/tiny.yaml]\n",
        "suite-capture-outside": "difftex_suite: 1\ncaptures: [{capture: /}]\n"
        "pipelines: [../pipelines/tiny.yaml]\n",
    }


def test_hostile_yaml_documents(sandbox):
    """Each fixed hostile document, through ``difftex validate`` in the folder its kind
    lives in (capture.yaml inside the capture, suites beside their pipelines)."""
    outcomes = {}
    for name, text in hostile_documents(sandbox).items():
        kind = name.split("-", 1)[0]
        if kind == "capture":
            path = sandbox.cap / "capture.yaml"
        else:
            path = sandbox.root / f"{kind}s" / "hostile.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            outcomes[name] = check_contract(sandbox, ["validate", str(path)], "hostile")
        finally:
            (sandbox.cap / "capture.yaml").write_text(sandbox.capture_text)
    expected_valid = {
        "capture-merge-key",
        "capture-metadata-200-deep",
        "capture-bom-crlf",
        "capture-unicode-keys",
        "capture-long-line",
        "pipeline-merge-stages",
    }
    assert {n for n, rc in outcomes.items() if rc == 0} == expected_valid


def test_yaml_that_is_not_a_regular_file(sandbox):
    work = sandbox.root / "work"
    fifo = work / "fifo.yaml"
    os.mkfifo(fifo)
    zero = work / "zero.yaml"
    zero.symlink_to("/dev/zero")
    folder = work / "folder.yaml"
    folder.mkdir()
    dangling = work / "dangling.yaml"
    dangling.symlink_to(work / "nowhere.yaml")
    sparse = work / "huge.yaml"
    with open(sparse, "wb") as fh:
        fh.truncate(65 * 2**20)
    try:
        for path in (fifo, zero, folder, dangling, sparse, work / "missing.yaml"):
            assert check_contract(sandbox, ["validate", str(path)], "not-a-file") == 2
        os.symlink(zero, sandbox.root / "cap2")  # also as a capture directory
        assert (
            check_contract(
                sandbox,
                ["validate", str(sandbox.root / "cap2")],
                "not-a-file",
            )
            == 2
        )
    finally:
        for path in (fifo, zero, dangling, sparse, sandbox.root / "cap2"):
            path.unlink()
        folder.rmdir()


FRAME_PATHS = {
    # image value -> what must happen: "refuse" (exit 2 at validation) or "drop" (exit 0,
    # the frame in frames.dropped) or "use" (a valid name for an existing file)
    "../outside/secret.png": "refuse",
    "frames/../../outside/secret.png": "refuse",
    "ABSOLUTE_SECRET": "refuse",
    "/dev/zero.png": "refuse",
    "frames/link-out.png": "refuse",  # symlink to outside/secret.png
    "frames/link-zero.png": "refuse",  # symlink to /dev/zero
    "frames/loop.png": "refuse",  # symlink loop
    "frames/nul\0.png": "refuse",
    "frames/\ud800.png": "refuse",
    "frames/" + "a" * 300 + ".png": "refuse",
    "frames/0001.txt": "refuse",
    "frames/missing.png": "drop",
    "frames/adir.png": "drop",  # a directory
    "frames/fifo.png": "drop",  # a FIFO
    "frames/link-in.png": "use",  # symlink to frames/0002.png
    "frames/ünïcødé 🎨.png": "use",
    "frames/./0003.png": "use",
    "frames//0004.png": "use",
}


def test_frame_paths_never_leave_the_capture(sandbox):
    frames = sandbox.cap / "frames"
    (frames / "link-out.png").symlink_to(sandbox.root / "outside" / "secret.png")
    (frames / "link-zero.png").symlink_to("/dev/zero")
    (frames / "loop.png").symlink_to(frames / "loop2.png")
    (frames / "loop2.png").symlink_to(frames / "loop.png")
    (frames / "link-in.png").symlink_to(frames / "0002.png")
    (frames / "adir.png").mkdir()
    os.mkfifo(frames / "fifo.png")
    shutil.copy(frames / "0001.png", frames / "ünïcødé 🎨.png")
    created = [
        "link-out.png",
        "link-zero.png",
        "loop.png",
        "loop2.png",
        "link-in.png",
        "fifo.png",
        "ünïcødé 🎨.png",
    ]
    doc = yaml.safe_load(sandbox.capture_text)
    try:
        for value, expected in FRAME_PATHS.items():
            image = (
                str(sandbox.root / "outside" / "secret.png")
                if value == "ABSOLUTE_SECRET"
                else value
            )
            for position in (1, 0):  # a plain frame, then the reference
                case = copy.deepcopy(doc)
                case["frames"][position]["image"] = image
                (sandbox.cap / "capture.yaml").write_text(
                    yaml.safe_dump(case, allow_unicode=True),
                    encoding="utf-8",
                    errors="surrogatepass",
                )
                out = sandbox.fresh_out()
                rc = check_contract(
                    sandbox,
                    sandbox.run_argv(out, "--no-cache", "--no-debug"),
                    "frame-path",
                    out,
                )
                want = 2 if expected == "refuse" or (expected == "drop" and position == 0) else 0
                assert rc == want, (value, position, rc)
                if rc == 0:
                    dropped = json.loads((out / "report.json").read_text())["frames"]["dropped"]
                    assert (str(position) in dropped) == (expected == "drop"), (value, dropped)
    finally:
        (sandbox.cap / "capture.yaml").write_text(sandbox.capture_text)
        for name in created:
            (frames / name).unlink()
        (frames / "adir.png").rmdir()


def test_out_directories_that_must_not_be_written(sandbox):
    """OUT naming a file, the capture, a folder inside it, a folder holding it, or a folder of
    someone's files: refused before anything is written."""
    for out in (
        sandbox.root / "outside" / "victim.txt",
        sandbox.cap,
        sandbox.cap / "frames",
        sandbox.cap / "new-inside",
        sandbox.root,
        sandbox.root / "outside",
        sandbox.root / "pipelines",
        Path("/dev/null"),
        Path("/"),
    ):
        rc = check_contract(
            sandbox,
            sandbox.run_argv(out, "--no-cache"),
            "out-policy",
            names=(str(out),),
        )
        assert rc == 2, out
    assert not (sandbox.cap / "new-inside").exists()
    victim = sandbox.root / "outside" / "victim.txt"
    for name, target in ((".difftex-lock", victim), (".difftex-staging", victim.parent)):
        out = sandbox.outs / f"planted-{name}"
        out.mkdir()
        (out / name).symlink_to(target)
        rc = check_contract(
            sandbox,
            sandbox.run_argv(out, "--no-cache", "--overwrite"),
            "out-policy",
            names=(str(out),),
        )
        assert rc == 2 and (out / name).is_symlink(), name
    assert victim.read_text() == "not difftex's\n"


SUBPROCESS_CASES = {
    "capture.yaml": "difftex_capture: !!python/object/apply:os.system ['touch PWNED']\n",
    "laughs.yaml": TINY_PIPELINE + f"description: {laughs()}\n",
    "scene.yaml": "difftex_scene: 1\ncamera: {width: .nan}\n",
    "broken.yaml": "difftex_pipeline: 1\nstages: [\n",
}


def test_contract_through_a_subprocess(sandbox):
    """The same contract from a real process: exit status, stderr, no traceback."""
    for name, text in SUBPROCESS_CASES.items():
        path = sandbox.work_file(name, text)
        before = sandbox.snapshot()
        proc = subprocess.run(
            [sys.executable, "-m", "difftex", "validate", str(path)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=sandbox.root / "cwd",
            env={**os.environ, "DIFFTEX_CACHE_DIR": str(sandbox.cache)},
        )
        CASES["subprocess"] += 1
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert lines and lines[-1].startswith("difftex: error: ") and str(path) in lines[-1]
        assert [line for line in lines if line.startswith("difftex: error")] == [lines[-1]]
        assert sandbox.snapshot() == before
    out = sandbox.fresh_out()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "difftex",
            "-q",
            "run",
            str(sandbox.pipeline),
            "--capture",
            str(sandbox.cap),
            "--out",
            str(out),
            "--no-debug",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=sandbox.root / "cwd",
        env={**os.environ, "DIFFTEX_CACHE_DIR": str(sandbox.cache)},
    )
    CASES["subprocess"] += 1
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.json").is_file() and (out / "diffuse.png").is_file()
    assert not (sandbox.root / "cwd" / "PWNED").exists()
    assert not list((sandbox.root / "cwd").iterdir())


# --------------------------------------------------------------------------- stage parameters

#: one stage of each kind after which a stage of the next kind has its inputs (the numpy chain);
#: aligners refine the matcher's alignment
CHAIN = [
    ("select", "selector", "selector.hemisphere"),
    ("align", "matcher", "matcher.sift"),
    ("refine", "aligner", None),
    ("score", "scorer", "scorer.ncc"),
    ("composite", "compositor", "compositor.min"),
    ("segment", "segmenter", "segmenter.floodfill"),
    ("fit", "fitter", "fitter.annealing"),
    ("reproject", "reprojector", "reprojector.warp"),
    ("roughness", "estimator", "estimator.roughness"),
]
#: hostile numbers (YAML text, the value it reads as) for every numeric parameter of every stage
HOSTILE_NUMBERS = [
    ("1.0e+308", 1e308),
    ("-1.0e+308", -1e308),
    (".nan", float("nan")),
    (".inf", float("inf")),
    ("9" * 400, int("9" * 400)),
    ("2147483647", 2**31 - 1),
    ("-2147483648", -(2**31)),
]


def numeric_params() -> list[tuple[str, object]]:
    """(stage name, Param) for every int and float parameter of every installed stage."""
    from difftex.registry import default_registry

    return [
        (entry.name, p)
        for entry in default_registry().entries()
        for p in entry.cls.params
        if p.type in ("int", "float")
    ]


def chain_pipeline(stage: str, with_text: str = "") -> tuple[str, str]:
    """A pipeline running ``stage`` after the stages that give it its inputs, and the id of
    ``stage`` in it; ``with_text`` is its ``with:`` mapping's body."""
    kind = stage.split(".", 1)[0]
    kinds = [k for _, k, _ in CHAIN]
    assert kind in kinds, f"no chain for a stage of kind {kind!r}: add it to CHAIN"
    lines = ["difftex_pipeline: 1", "name: sweep", "seed: 0", "stages:"]
    for sid, k, default in CHAIN[: kinds.index(kind) + 1]:
        use = stage if k == kind else default
        if use is None:
            continue
        lines += [f"  - id: {sid}", f"    use: {use}"]
        if k == kind and with_text:
            lines.append(f"    with: {{{with_text}}}")
        if k == kind:
            return "\n".join(lines) + "\n", sid
    raise AssertionError(stage)


def declared_accepts(param, value) -> bool:
    """Whether ``value`` is inside what ``param`` declares (type, finiteness, range, choices)."""
    import math

    from difftex.params import INT_LIMIT

    if param.type == "int":
        if not isinstance(value, int):
            return False
        low = -INT_LIMIT if param.minimum is None else param.minimum
        high = INT_LIMIT if param.maximum is None else param.maximum
    else:
        try:
            if not math.isfinite(float(value)):
                return False
        except OverflowError:
            return False
        low = -math.inf if param.minimum is None else param.minimum
        high = math.inf if param.maximum is None else param.maximum
    if param.choices is not None and value not in param.choices:
        return False
    return low <= value <= high


def check_param_value(box: Sandbox, argv: list[str], kind: str, param, value, label: str):
    """Exit 0 (or 2 from a cross-parameter check) for a value the parameter declares, exit 2
    naming the parameter for any other; never 1 (check_contract)."""
    before = box.snapshot()
    rc, stdout, stderr = invoke(argv)
    CASES[kind] += 1
    detail = f"{label} = {str(value)[:40]}: exit {rc}\n{stderr[-1000:]}"
    assert rc in (0, 2), detail
    assert "Traceback" not in stderr and "internal error" not in stderr, detail
    assert box.snapshot() == before, detail
    errors = [line for line in stderr.splitlines() if line.startswith("difftex: error: ")]
    if rc == 2:
        assert len(errors) == 1 and errors[0] == stderr.strip().splitlines()[-1], detail
    if not declared_accepts(param, value):
        assert rc == 2 and param.name in errors[0], detail
    return rc


def test_every_numeric_stage_parameter_refuses_hostile_values(sandbox):
    """Every int and float parameter of every installed stage, each hostile number in its
    stage's ``with:``, through ``difftex validate``: exit 0 when the declared range holds the
    value, else exit 2 naming the parameter (enumerated from the registry, 7 values each)."""
    params = numeric_params()
    assert len(params) >= 100
    bases = {}
    for stage, param in params:
        if stage not in bases:
            text, sid = chain_pipeline(stage)
            path = sandbox.work_file("sweep.yaml", text)
            assert invoke(["validate", str(path)])[0] == 0, text
            bases[stage] = sid
        for text_value, value in HOSTILE_NUMBERS:
            text, _ = chain_pipeline(stage, f"{param.name}: {text_value}")
            path = sandbox.work_file("sweep.yaml", text)
            check_param_value(
                sandbox,
                ["validate", str(path)],
                "param-with",
                param,
                value,
                f"{stage}.{param.name}",
            )


def test_hostile_overrides_of_every_stage_parameter(sandbox):
    """``--set ID.PARAM=VALUE`` for drawn numeric parameters of every stage and drawn hostile
    numbers (the run stops at a missing capture when the override is accepted)."""
    params = numeric_params()
    numbers = st.one_of(
        st.sampled_from([v for _, v in HOSTILE_NUMBERS]),
        st.sampled_from([0, -1, 1, 2**31, 2**63 - 1, 2**63, 10**30, 5e-324, -0.0]),
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=True, allow_infinity=True),
    )
    missing = sandbox.root / "no-such-capture"

    def as_text(value) -> str:
        if isinstance(value, float):
            return (
                ".nan"
                if value != value
                else ".inf"
                if value == float("inf")
                else "-.inf"
                if value == float("-inf")
                else repr(value)
            )
        return str(value)

    @fuzz(300)
    @given(st.sampled_from(params), numbers)
    def case(stage_param, value):
        stage, param = stage_param
        text, sid = chain_pipeline(stage)
        path = sandbox.work_file("override.yaml", text)
        rc = check_param_value(
            sandbox,
            [
                "run",
                str(path),
                "--capture",
                str(missing),
                "--out",
                str(sandbox.fresh_out()),
                "--set",
                f"{sid}.{param.name}={as_text(value)}",
            ],
            "param-set",
            param,
            value,
            f"{stage}.{param.name}",
        )
        assert rc == 2  # refused, or stopped at the missing capture

    case()


def test_zz_summary_of_fuzz_and_corpus_cases(capsys):
    """The summary line: every case replayed in this session, fixed (tests/corpus) and
    generated (this file); at least 2,000 when both files run in full."""
    fixed = sum(n for k, n in CASES.items() if k.startswith("corpus:"))
    total = sum(CASES.values())
    with capsys.disabled():
        print(
            f"\nfuzz + corpus cases replayed: {total} ({fixed} fixed, {total - fixed} "
            f"generated): {dict(sorted(CASES.items()))}"
        )
        if PEAKS:
            worst = max(PEAKS, key=PEAKS.get)
            print(f"corpus subprocess peak RSS: worst {PEAKS[worst]:.0f} MB ({worst})")
