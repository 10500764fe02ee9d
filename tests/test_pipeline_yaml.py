"""Pipeline files: every error names file:line:column and the fix."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml
from framework_stages import ALL
from helpers import line_of

from difftex import yamlio
from difftex.errors import PipelineError, YamlError
from difftex.pipeline import load_pipeline
from difftex.registry import Registry


@pytest.fixture
def registry():
    r = Registry()
    for cls in ALL:
        r.add(cls, "tests")
    return r


GOOD = """\
difftex_pipeline: 1
name: demo
seed: 7
stages:
  - id: pick
    use: test.pick
    with: {count: 3}
  - id: mean
    use: test.mean
  - id: mask
    use: test.threshold
    with:
      level: 0.4
"""


def write(tmp_path, text, name="p.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(tmp_path, text, registry, overrides=()):
    path = write(tmp_path, text)
    with pytest.raises((PipelineError, YamlError)) as info:
        load_pipeline(path, registry, overrides)
    return info.value


def test_good_pipeline_wires_by_slot_name(tmp_path, registry):
    p = load_pipeline(write(tmp_path, GOOD), registry)
    assert (p.name, p.seed) == ("demo", 7)
    assert [s.id for s in p.order()] == ["pick", "mean", "mask"]
    assert p.stage("mean").inputs == {
        "capture": ("capture", "capture"),
        "selection": ("pick", "selection"),
    }
    assert p.stage("mask").inputs == {"diffuse": ("mean", "diffuse")}
    assert p.stage("pick").params == {"count": 3}
    assert p.stage("mask").params == {"level": 0.4, "mode": "above"}


def test_unknown_plugin_suggests_the_close_name(tmp_path, registry):
    text = GOOD.replace("use: test.mean", "use: test.maen")
    err = error_of(tmp_path, text, registry)
    assert err.line == line_of(text, "test.maen")
    assert "did you mean 'test.mean'" in str(err)
    assert "difftex plugins" in str(err)


def test_unknown_top_level_key(tmp_path, registry):
    text = GOOD.replace("seed: 7", "seed: 7\nsede: 3")
    err = error_of(tmp_path, text, registry)
    assert (err.line, err.column) == (line_of(text, "sede"), 1)
    assert "did you mean 'seed'" in str(err)


def test_unknown_parameter_points_at_the_key(tmp_path, registry):
    text = GOOD.replace("level: 0.4", "levle: 0.4")
    err = error_of(tmp_path, text, registry)
    assert (err.line, err.column) == (line_of(text, "levle"), 7)
    assert "did you mean 'level'" in str(err)


def test_wrong_parameter_type(tmp_path, registry):
    text = GOOD.replace("count: 3", "count: three")
    err = error_of(tmp_path, text, registry)
    assert err.line == line_of(text, "count: three")
    assert "pick.count must be an integer" in str(err)


def test_parameter_out_of_range_and_bad_choice(tmp_path, registry):
    err = error_of(tmp_path, GOOD.replace("level: 0.4", "level: 1.5"), registry)
    assert "<= 1.0" in str(err) and err.line == line_of(GOOD, "level: 0.4")
    err = error_of(tmp_path, GOOD.replace("level: 0.4", "mode: abve"), registry)
    assert "did you mean 'above'" in str(err)


def test_bool_is_not_an_integer(tmp_path, registry):
    err = error_of(tmp_path, GOOD.replace("count: 3", "count: true"), registry)
    assert "must be an integer" in str(err)


def test_duplicate_keys_are_refused(tmp_path, registry):
    text = GOOD.replace("seed: 7", "seed: 7\nseed: 8")
    err = error_of(tmp_path, text, registry)
    assert err.line == 4 and "duplicate key 'seed'" in str(err)


def test_python_tags_are_refused(tmp_path, registry):
    text = GOOD.replace("name: demo", "name: !!python/object/apply:os.system ['true']")
    err = error_of(tmp_path, text, registry)
    assert err.line == 2 and "not allowed" in str(err)


def test_broken_wiring_names_the_missing_input(tmp_path, registry):
    text = GOOD.replace("  - id: pick\n    use: test.pick\n    with: {count: 3}\n", "")
    err = error_of(tmp_path, text, registry)
    assert err.line == line_of(text, "id: mean")
    assert "needs input 'selection'" in str(err)


def test_explicit_wiring_to_unknown_stage_and_slot(tmp_path, registry):
    text = GOOD.replace(
        "    use: test.threshold\n", "    use: test.threshold\n    inputs: {diffuse: maen}\n"
    )
    err = error_of(tmp_path, text, registry)
    assert "unknown stage 'maen'" in str(err) and "did you mean 'mean'" in str(err)
    text = GOOD.replace(
        "    use: test.threshold\n", "    use: test.threshold\n    inputs: {difuse: mean}\n"
    )
    err = error_of(tmp_path, text, registry)
    assert err.line == line_of(text, "difuse") and "has no input 'difuse'" in str(err)


def test_explicit_wiring_checks_artifact_types(tmp_path, registry):
    text = GOOD.replace(
        "    use: test.threshold\n",
        "    use: test.threshold\n    inputs: {diffuse: pick.selection}\n",
    )
    err = error_of(tmp_path, text, registry)
    assert "needs Image but stage 'pick' gives Selection" in str(err)


def test_explicit_wiring_reorders_by_dependency(tmp_path, registry):
    text = """\
difftex_pipeline: 1
stages:
  - id: mean
    use: test.mean
    inputs: {selection: pick}
  - id: pick
    use: test.pick
"""
    p = load_pipeline(write(tmp_path, text), registry)
    assert [s.id for s in p.order()] == ["pick", "mean"]


def test_cycles_are_refused(tmp_path, registry):
    text = """\
difftex_pipeline: 1
stages:
  - id: a
    use: test.noise
    inputs: {diffuse: b}
  - id: b
    use: test.noise
    inputs: {diffuse: a}
"""
    err = error_of(tmp_path, text, registry)
    assert "cycle" in str(err)


def test_duplicate_stage_ids(tmp_path, registry):
    text = GOOD.replace("id: mask", "id: mean")
    err = error_of(tmp_path, text, registry)
    assert "used twice (first at line 8)" in str(err)
    assert err.line == 10


def test_overrides_use_the_same_validation(tmp_path, registry):
    path = write(tmp_path, GOOD)
    p = load_pipeline(path, registry, ["pick.count=5", "mask.mode=below", "seed=11"])
    assert p.stage("pick").params["count"] == 5
    assert p.stage("mask").params["mode"] == "below"
    assert p.seed == 11
    for bad, needle in [
        ("pick.count=x", "must be an integer"),
        ("pick.cont=3", "did you mean 'count'"),
        ("pik.count=3", "did you mean 'pick'"),
        ("count=3", "STAGE_ID.PARAM"),
        ("mask.level=2", "<= 1.0"),
        ("seed=-1", "non-negative"),
    ]:
        with pytest.raises(PipelineError) as info:
            load_pipeline(path, registry, [bad])
        assert needle in str(info.value), bad
        assert str(info.value).startswith(f"--set {bad}")


def test_version_and_shape_errors(tmp_path, registry):
    err = error_of(tmp_path, GOOD.replace("difftex_pipeline: 1", "difftex_pipeline: 2"), registry)
    assert "unsupported pipeline version 2" in str(err)
    err = error_of(tmp_path, "stages: []\n", registry)
    assert "difftex_pipeline: 1" in str(err)
    err = error_of(tmp_path, "difftex_pipeline: 1\nstages: []\n", registry)
    assert "no stages" in str(err)
    err = error_of(tmp_path, "difftex_pipeline: 1\nstages:\n  - use: [1]\n", registry)
    assert "must be a string" in str(err) and err.line == 3
    err = error_of(tmp_path, "difftex_pipeline: 1\nstages: [\n", registry)
    assert "not valid YAML" in str(err)


def test_error_message_is_one_line(tmp_path, registry):
    err = error_of(tmp_path, GOOD.replace("count: 3", "count: 'a\nb'"), registry)
    assert "\n" not in str(err)


# ------------------------------------------------------------- libyaml and the pure loader

REPO = Path(__file__).resolve().parents[1]
needs_libyaml = pytest.mark.skipif(not yaml.__with_libyaml__, reason="PyYAML without libyaml")


def marked(value):
    """``value`` as plain tuples holding every mark, to compare two loads exactly."""
    if isinstance(value, yamlio.MarkedDict):
        return (
            "map",
            value.mark,
            [
                (marked(k), value.key_marks[k], value.value_marks[k], marked(v))
                for k, v in value.items()
            ],
        )
    if isinstance(value, yamlio.MarkedList):
        return ("seq", value.mark, [(m, marked(v)) for v, m in zip(value, value.item_marks)])
    if isinstance(value, float):
        return ("float", "nan" if math.isnan(value) else repr(value))
    return (type(value).__name__, value)


def load_both(monkeypatch, text):
    """loads_yaml as it is, and with the pure-Python loader only: each a value or an error."""

    def load():
        try:
            return marked(yamlio.loads_yaml(text, "f.yaml"))
        except YamlError as exc:
            return ("error", str(exc), exc.line, exc.column)

    fast = load()
    with monkeypatch.context() as m:
        m.setattr(yamlio, "_CMarkingLoader", None)
        pure = load()
    return fast, pure


def read_with(loader_class, text):
    loader = loader_class(text, "f.yaml")
    try:
        return marked(loader.construct_document(loader.get_single_node()))
    finally:
        loader.dispose()


TRUTH_LIKE = yaml.safe_dump(
    {
        "difftex_truth": 1,
        "material_corners": [[191.08364473, 143.571006], [763.46517648, 146.17544465]],
        "texture_to_reference": [[1.349796523376, -0.0169821, 191.75], [3.2529836e-05, 0, 1.0]],
        "roughness": None,
        "model": "R_reported = Rz(yaw_bias) @ exp(drift_axis*rate*t) @ exp(noise) @ R_true",
        "convention": "texel (i, j) centre at OpenCV (i, j); corner (0, 0) is (-0.5, -0.5) " * 3,
        "frames": [
            {
                "image": f"frames/{i:04d}.png",
                "homography": [[1.0, 0.0, -0.5 * i], [0.0, 1.0, 2.5e-7 * i], [0.0, 0.0, 1.0]],
                "on_material": i % 2 == 0,
                "exposure": 0.6535926191772443,
                "count": i,
            }
            for i in range(40)
        ],
    },
    sort_keys=False,
)
HANDWRITTEN = r"""# flow and block collections, anchors, a merge, tags, scalars of each kind
base: &base {a: 1, b: [1e3, 1.5E-3, -.inf, .NaN, 0x1F, 0o17, 1_000, 12:30:00]}
derived:
  <<: *base
  b: 2
list:
- plain words, with commas
- 'single ''quoted'''
- "double \u00e9 \x41 \n"
- |
  literal
    block
- >-
  folded
  block
- !!str 12
- !!float 1
- !!binary aGVsbG8=
- !!timestamp 2001-12-14t21:59:43.10-05:00
- [nested, [flow, {k: v}]]
- {x: 1, "y": [2, 3]}
- yes
- ~
- é😀 unicode
""".replace("\n- ~", "\r\n- ~\r")


@needs_libyaml
def test_libyaml_reads_every_document_as_the_pure_loader_does(monkeypatch):
    """The libyaml loader gives the very values and marks of the pure-Python one: every YAML
    file in the repository, a truth.yaml-like file and a hand-written one of every kind."""
    files = [
        p
        for folder in ("pipelines", "scenes", "suites", "tests", "examples")
        for p in sorted((REPO / folder).rglob("*.yaml"))
    ]
    texts = [f.read_text(encoding="utf-8") for f in files] + [TRUTH_LIKE, HANDWRITTEN]
    assert len(texts) > 20
    for text in texts:
        fast, pure = load_both(monkeypatch, text)
        assert fast == pure
    # and not through the fallback: libyaml's loader itself reads them alike
    for text in (TRUTH_LIKE, HANDWRITTEN):
        assert read_with(yamlio._CMarkingLoader, text) == read_with(yamlio._MarkingLoader, text)


@needs_libyaml
@pytest.mark.parametrize(
    "text",
    [
        "a: [1, 2\n",  # syntax errors
        "a: 1\n b: 2\n",
        "a: b: c\n",
        "- a\nb: c\n",
        "a: 'unclosed\n",
        "a: *nowhere\n",
        "--- a\n--- b\n",
        "a: 1\na: 2\n",  # the constructor's errors
        "a: !!int abc\n",
        "a: !!python/name:os.system\n",
        "a: 1\t\nb: 2\n",  # what libyaml accepts and PyYAML refuses: a tab,
        "a: [x?y]\n",  # '?' in a flow scalar,
        "a: |#\n  b\n",  # '#' right after a block scalar's or a directive's header
        "%YAML 1.1#\n--- a\n",
        "a: {b: }\n",  # libyaml marks an empty value elsewhere
        "a: 1\nb: {'x\ufeffy': 1}\n",  # and counts a BOM as a column
        "a: \x07\n",  # the reader's character check
        "[" * 60 + "]" * 60,  # nested deeper than _C_MAX_DEPTH
    ],
)
def test_errors_and_disagreements_read_as_the_pure_loader_does(monkeypatch, text):
    """A syntax or constructor error, and each construct where libyaml and PyYAML's own parser
    disagree, comes out exactly as from the pure-Python loader: message, line and column."""
    fast, pure = load_both(monkeypatch, text)
    assert fast == pure
