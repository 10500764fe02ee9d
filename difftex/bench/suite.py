"""Benchmark suite files, version 1 (docs/bench.md): parse and validate with file:line errors.

A suite is YAML written by people, so every mistake points at ``suite.yaml:line:column``. The
pipelines it names are loaded (and their ``set`` variants and frame counts applied) while the
suite is validated, so a typo in a stage parameter fails before anything is rendered. Scene
files are checked for existence here; their ``set`` values are validated by the simulator when
the scene is rendered (the framework does not import the simulator).

Paths in a suite are relative to the suite file.
"""

from __future__ import annotations

import dataclasses
import glob as globlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from difftex.errors import DifftexError, YamlError
from difftex.yamlio import MarkedDict, Node, check_value, load_yaml

SUITE_VERSION = 1
TOP_KEYS = [
    "difftex_suite",
    "name",
    "description",
    "scene_set",
    "scenes",
    "captures",
    "pipelines",
    "frames",
    "frames_param",
    "cache",
    "debug",
    "workers",
    "expect",
    "reference_times",
]
DEFAULT_FRAMES_PARAM = "select.count"
SCENE_SUFFIXES = (".yaml", ".yml")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=,@\[\]-]*$")


class SuiteError(YamlError):
    """A suite file that does not match the schema or names something that cannot be run."""


@dataclass(frozen=True)
class Input:
    """One thing to run pipelines on: a scene to simulate, or an existing capture directory."""

    name: str
    kind: str  # "scene" or "capture"
    path: Path
    sets: dict = field(default_factory=dict)  # dotted scene key -> value (scenes only)
    line: int | None = None
    split: str | None = None  # "train" or "heldout" for a family member, else None
    family: str | None = None  # the family entry's name (members only)

    @property
    def slug(self) -> str:
        return slug(self.name)


@dataclass(frozen=True)
class PipelineVariant:
    """A pipeline file with ``--set`` overrides (``STAGE_ID.PARAM=VALUE`` strings)."""

    name: str
    path: Path
    overrides: tuple[str, ...] = ()
    line: int | None = None

    @property
    def slug(self) -> str:
        return slug(self.name)


@dataclass(frozen=True)
class Combination:
    """One run: an input, a pipeline variant and (optionally) a frame count."""

    input: Input
    pipeline: PipelineVariant
    frames: int | None
    frames_param: str = DEFAULT_FRAMES_PARAM

    @property
    def id(self) -> str:
        tail = f"__n{self.frames:03d}" if self.frames is not None else ""
        return f"{self.input.slug}__{self.pipeline.slug}{tail}"

    @property
    def overrides(self) -> list[str]:
        """The pipeline's overrides, then the frame count's (which wins)."""
        extra = [f"{self.frames_param}={self.frames}"] if self.frames is not None else []
        return list(self.pipeline.overrides) + extra

    @property
    def key(self) -> tuple[str, str, int | None]:
        return (self.input.name, self.pipeline.name, self.frames)


@dataclass(frozen=True)
class Expectation:
    """Bounds that the metrics of matching runs must meet (``None`` fields match anything)."""

    scenes: tuple[str, ...] | None
    pipelines: tuple[str, ...] | None
    frames: int | None
    max: dict
    min: dict
    line: int | None = None

    def matches(self, combo: Combination) -> bool:
        return (
            (
                self.scenes is None
                or combo.input.name in self.scenes
                or combo.input.family in self.scenes
            )
            and (self.pipelines is None or combo.pipeline.name in self.pipelines)
            and (self.frames is None or self.frames == combo.frames)
        )


@dataclass
class Suite:
    path: Path
    name: str
    description: str
    inputs: list[Input]
    pipelines: list[PipelineVariant]
    frames: list[int] | None = None
    frames_param: str = DEFAULT_FRAMES_PARAM
    cache: bool = True
    debug: bool = True
    workers: int | None = None  # None: sized to the machine
    expectations: list[Expectation] = field(default_factory=list)
    reference_times: dict | None = None  # {"label": str, "seconds": {frames: seconds}}

    def combinations(self) -> list[Combination]:
        """Every input x pipeline x frame count, in suite order."""
        counts = self.frames or [None]
        return [
            Combination(i, p, n, self.frames_param)
            for i in self.inputs
            for p in self.pipelines
            for n in counts
        ]

    def expectations_for(self, combo: Combination) -> list[Expectation]:
        return [e for e in self.expectations if e.matches(combo)]

    def select_split(self, split: str = "all") -> Suite:
        """The suite with only the family members of ``split`` (``train`` or ``heldout``);
        ``all`` keeps every input, families or not. Inputs outside any family belong to no
        split, so only ``all`` keeps them."""
        from .families import SPLIT_CHOICES

        if split not in SPLIT_CHOICES:
            raise SuiteError(
                f"unknown split {split!r}", self.path, fix="choose train, heldout or all"
            )
        if split == "all":
            return self
        inputs = [i for i in self.inputs if i.split == split]
        if not inputs:
            raise SuiteError(
                f"the suite has no {split} scenes (no scene entry lists seeds: {{{split}: ...}})",
                self.path,
                fix="pass --split all, or add seeds to a scene entry",
            )
        return dataclasses.replace(self, inputs=inputs)


def slug(name: str) -> str:
    """A file-name-safe form of a label (used for run directories)."""
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", name).strip("_") or "x"


def value_text(value: Any) -> str:
    """A value as ``--set`` text: strings as they are, everything else as JSON (valid YAML)."""
    return value if isinstance(value, str) else json.dumps(value)


# --------------------------------------------------------------------------- loading


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite file; raises :class:`SuiteError` (or the error of a pipeline
    file it names) with file:line:column."""
    path = Path(path)
    data = load_yaml(path)
    node = Node(data, path, error=SuiteError)
    if "difftex_suite" not in node.data:
        node.fail(
            "not a difftex suite: 'difftex_suite: 1' is missing",
            fix="start the file with 'difftex_suite: 1'",
        )
    node.check_keys(TOP_KEYS, required=["difftex_suite", "pipelines"])
    version = node.get("difftex_suite", int)
    if version != SUITE_VERSION:
        node.fail(
            f"unsupported suite version {version}",
            "difftex_suite",
            fix=f"this difftex reads difftex_suite: {SUITE_VERSION}",
        )
    base = path.parent
    scene_set = _sets(node, "scene_set") if node.has("scene_set") else {}
    inputs = _scenes(node, base, scene_set) + _captures(node, base)
    if not inputs:
        node.fail("the suite names no scene and no capture", fix="add 'scenes:' or 'captures:'")
    _unique(node, [(i.name, i.line) for i in inputs], "input", "scenes")
    _unique(node, [(i.slug, i.line) for i in inputs], "input (as a folder name)", "scenes")
    frames_param = node.get("frames_param", str, DEFAULT_FRAMES_PARAM)
    frames = _frames(node)
    pipelines = _pipelines(node, base, frames, frames_param)
    _unique(node, [(p.name, p.line) for p in pipelines], "pipeline", "pipelines")
    _unique(node, [(p.slug, p.line) for p in pipelines], "pipeline (as a folder name)", "pipelines")
    workers = None
    if node.has("workers"):
        raw = node.data["workers"]
        workers = None if raw == "auto" else node.get("workers", int, minimum=1)
    suite = Suite(
        path=path,
        name=node.get("name", str, path.stem),
        description=node.get("description", str, ""),
        inputs=inputs,
        pipelines=pipelines,
        frames=frames,
        frames_param=frames_param,
        cache=node.get("cache", bool, True),
        debug=node.get("debug", bool, True),
        workers=workers,
        reference_times=_reference_times(node),
    )
    suite.expectations = _expectations(node, suite)
    return suite


def validate_file(path: str | Path) -> None:
    """Entry point for ``difftex validate SUITE.yaml`` (group ``difftex.validators``)."""
    load_suite(path)


def _line(mark) -> int | None:
    return mark[0] if mark else None


def _unique(node: Node, names: list[tuple[str, int | None]], what: str, key: str) -> None:
    seen: dict[str, int | None] = {}
    for name, line in names:
        if name in seen:
            raise SuiteError(
                f"{what} name {name!r} is used twice (first at line {seen[name]})",
                node.path,
                line,
                fix="give each entry a unique 'name:'",
            )
        seen[name] = line


def _name(item: Node, default: str) -> str:
    name = item.get("name", str, default)
    if not _NAME_RE.match(name):
        item.fail(
            f"name {name!r} is not a valid label",
            "name",
            fix="use letters, digits and . _ + - = , @ [ ]",
        )
    return name


def _sets(node: Node, key: str) -> dict:
    """A ``set:`` mapping of dotted keys to values."""
    sets = node.child(key)
    out = {}
    for k, v in sets.data.items():
        if not isinstance(k, str) or not all(k.split(".")):
            sets.fail(
                f"{sets.context} key {k!r} is not a dotted name",
                k,
                at_value=False,
                fix="write e.g. camera.width: 320",
            )
        if isinstance(v, dict):
            sets.fail(
                f"{sets.context}.{k} must be a value, not a mapping",
                k,
                fix="write the full dotted key for each value",
            )
        out[k] = v
    return out


def _items(node: Node, key: str) -> list[tuple[Any, tuple[int, int]]]:
    if not node.has(key):
        return []
    if node.data[key] is None:
        return []
    return node.items_of(key)


def _expand_glob(item: Node, base: Path, suffixes: tuple[str, ...] | None) -> list[Path]:
    pattern = item.get("glob", str)
    matches = sorted(Path(p) for p in globlib.glob(str(base / pattern)))
    if suffixes is not None:
        matches = [p for p in matches if p.suffix in suffixes]
    if not matches:
        item.fail(
            f"glob {pattern!r} matches no file (relative to {base})",
            "glob",
            fix="check the pattern; paths are relative to the suite file",
        )
    return matches


def _scenes(node: Node, base: Path, scene_set: dict) -> list[Input]:
    out: list[Input] = []
    for i, (raw, mark) in enumerate(_items(node, "scenes")):
        item = _item_node(raw, mark, node.path, f"scenes[{i}]", "scene")
        item.check_keys(["scene", "glob", "name", "set", "vary", "seeds"])
        sets = dict(scene_set)
        if item.has("set"):
            sets.update(_sets(item, "set"))
        if item.has("glob") == item.has("scene"):
            item.fail(
                f"scenes[{i}] needs exactly one of 'scene:' or 'glob:'",
                fix="write scene: FILE.yaml or glob: '../scenes/*.yaml'",
            )
        if item.has("glob"):
            if item.has("name"):
                item.fail(
                    "a glob entry takes its names from the files",
                    "name",
                    fix="remove 'name:' or list the scene on its own",
                )
            for key in ("vary", "seeds"):
                if item.has(key):
                    item.fail(
                        f"a glob entry cannot be a family ('{key}:')",
                        key,
                        at_value=False,
                        fix="list the family's scene file on its own with 'scene:'",
                    )
            listed = {(i.path, tuple(sorted(i.sets.items()))) for i in out}
            for p in _expand_glob(item, base, SCENE_SUFFIXES):
                if (p.resolve(), tuple(sorted(sets.items()))) not in listed:
                    out.append(Input(p.stem, "scene", p.resolve(), sets, _line(mark)))
            continue
        path = base / item.get("scene", str)
        if path.suffix not in SCENE_SUFFIXES:
            item.fail(
                f"scene {item.data['scene']!r} is not a .yaml file",
                "scene",
                fix="name a scene file, e.g. ../scenes/studio.yaml",
            )
        if not path.is_file():
            item.fail(
                f"scene file {str(path)!r} not found",
                "scene",
                fix="paths are relative to the suite file",
            )
        name = _name(item, path.stem)
        if item.has("vary") or item.has("seeds"):
            out.extend(_family(item, name, path.resolve(), sets, _line(mark)))
        else:
            out.append(Input(name, "scene", path.resolve(), sets, _line(mark)))
    return out


def _family(item: Node, name: str, path: Path, sets: dict, line: int | None) -> list[Input]:
    """One input per seed of a family entry (:mod:`.families`), its values checked against the
    scene schema when a simulator is installed."""
    from .families import check_member, draw, member_name, parse_seeds, parse_vary, scene_loader

    if not item.has("seeds"):
        item.fail(
            "'vary:' needs 'seeds:' (one scene is made per seed)",
            "vary",
            at_value=False,
            fix="add e.g. seeds: {train: [1], heldout: [101]}",
        )
    varies = parse_vary(item) if item.has("vary") else []
    loader = scene_loader()
    out = []
    for seed, split in parse_seeds(item):
        member = member_name(name, seed)
        base = {**sets, "seed": seed}
        drawn = draw(varies, name, seed)
        if loader is not None:
            check_member(loader, path, base, drawn, varies, item, member)
        out.append(Input(member, "scene", path, {**base, **drawn}, line, split, name))
    return out


def _captures(node: Node, base: Path) -> list[Input]:
    out: list[Input] = []
    for i, (raw, mark) in enumerate(_items(node, "captures")):
        item = _item_node(raw, mark, node.path, f"captures[{i}]", "capture")
        item.check_keys(["capture", "name"], required=["capture"])
        path = base / item.get("capture", str)
        if not (path / "capture.yaml").is_file():
            item.fail(
                f"{str(path)!r} is not a capture directory (no capture.yaml)",
                "capture",
                fix="name a folder holding capture.yaml; paths are relative to the suite",
            )
        out.append(
            Input(_name(item, path.resolve().name), "capture", path.resolve(), {}, _line(mark))
        )
    return out


def _item_node(raw, mark, path: str, context: str, short_key: str) -> Node:
    """A list item as a Node; a bare string is shorthand for ``{short_key: string}``."""
    if isinstance(raw, str):
        data = MarkedDict({short_key: raw})
        data.mark = mark
        data.key_marks[short_key] = mark
        data.value_marks[short_key] = mark
        raw = data
    return Node(raw, path, context, mark, SuiteError)


def _frames(node: Node) -> list[int] | None:
    if not node.has("frames") or node.data["frames"] is None:
        return None
    raw = node.data["frames"]
    if isinstance(raw, int) and not isinstance(raw, bool):
        values = [node.get("frames", int, minimum=1)]
    else:
        values = []
        for j, (v, m) in enumerate(node.items_of("frames")):
            values.append(
                check_value(v, int, f"frames[{j}]", node.path, m, minimum=1, error=SuiteError)
            )
    if not values:
        node.fail("frames is an empty list", "frames", fix="list frame counts or remove it")
    if len(set(values)) != len(values):
        node.fail("frames lists a count twice", "frames", fix="list each count once")
    return values


def _pipeline_overrides(item: Node) -> tuple[str, ...]:
    if not item.has("set"):
        return ()
    raw = item.data["set"]
    if isinstance(raw, list):
        out = []
        for j, (v, m) in enumerate(item.items_of("set")):
            text = check_value(v, str, f"{item.context}.set[{j}]", item.path, m, error=SuiteError)
            if "=" not in text:
                raise SuiteError(
                    f"override {text!r} is not STAGE_ID.PARAM=VALUE",
                    item.path,
                    *m,
                    fix="write e.g. align.estimator=usac_magsac",
                )
            out.append(text)
        return tuple(out)
    return tuple(f"{k}={value_text(v)}" for k, v in _sets(item, "set").items())


def _variant_name(path: Path, overrides: tuple[str, ...]) -> str:
    if not overrides:
        return path.stem
    return f"{path.stem}[{','.join(o.replace(' ', '') for o in overrides)}]"


def _pipelines(
    node: Node, base: Path, frames: list[int] | None, frames_param: str
) -> list[PipelineVariant]:
    from difftex.pipeline import load_pipeline

    out: list[PipelineVariant] = []
    items = node.items_of("pipelines")
    if not items:
        node.fail("the suite names no pipeline", "pipelines", fix="list pipeline files")
    for i, (raw, mark) in enumerate(items):
        item = _item_node(raw, mark, node.path, f"pipelines[{i}]", "pipeline")
        item.check_keys(["pipeline", "glob", "name", "set"])
        if item.has("glob") == item.has("pipeline"):
            item.fail(
                f"pipelines[{i}] needs exactly one of 'pipeline:' or 'glob:'",
                fix="write pipeline: FILE.yaml or glob: '../pipelines/*.yaml'",
            )
        overrides = _pipeline_overrides(item)
        if item.has("glob"):
            if item.has("name"):
                item.fail(
                    "a glob entry takes its names from the files",
                    "name",
                    fix="remove 'name:' or list the pipeline on its own",
                )
            listed = {(v.path, v.overrides) for v in out}  # a glob adds only the others
            paths = [
                p
                for p in _expand_glob(item, base, (".yaml", ".yml"))
                if (p.resolve(), overrides) not in listed
            ]
            variants = [
                PipelineVariant(_variant_name(p, overrides), p.resolve(), overrides, _line(mark))
                for p in paths
            ]
        else:
            path = base / item.get("pipeline", str)
            if not path.is_file():
                item.fail(
                    f"pipeline file {str(path)!r} not found",
                    "pipeline",
                    fix="paths are relative to the suite file",
                )
            variants = [
                PipelineVariant(
                    _name(item, _variant_name(path, overrides)),
                    path.resolve(),
                    overrides,
                    _line(mark),
                )
            ]
        for variant in variants:
            load_pipeline(variant.path)  # the pipeline file's own errors, as they are
            where = item.value_mark("set") if item.has("set") else mark
            _try_overrides(variant, list(overrides), node.path, where)
            if frames:
                _try_overrides(
                    variant,
                    list(overrides) + [f"{frames_param}={frames[0]}"],
                    node.path,
                    node.value_mark("frames"),
                    hint=f"frames are applied as --set {frames_param}=N; "
                    "set 'frames_param:' to the selector's count parameter",
                )
        out.extend(variants)
    return out


def _try_overrides(
    variant: PipelineVariant, overrides: list[str], path: str, mark, hint: str | None = None
) -> None:
    from difftex.pipeline import load_pipeline

    if not overrides:
        return
    try:
        load_pipeline(variant.path, overrides=overrides)
    except DifftexError as exc:
        raise SuiteError(
            f"pipeline {variant.name!r}: {exc.message}",
            path,
            *(mark or (None,)),
            fix=hint or exc.fix,
        ) from None


def _reference_times(node: Node) -> dict | None:
    ref = node.child("reference_times", None)
    if ref is None:
        return None
    ref.check_keys(["label", "seconds"], required=["seconds"])
    seconds = ref.child("seconds")
    table = {}
    for k in seconds.data:
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            seconds.fail(
                f"reference_times.seconds key {k!r} must be a frame count",
                k,
                at_value=False,
                fix="write e.g. 30: 150",
            )
        table[k] = seconds.get(k, "number", minimum=0)
    return {"label": ref.get("label", str, "reference"), "seconds": table}


def _expectations(node: Node, suite: Suite) -> list[Expectation]:
    from difftex.metrics import METRIC_KEYS

    out = []
    inputs = [i.name for i in suite.inputs]
    inputs += [f for f in dict.fromkeys(i.family for i in suite.inputs) if f and f not in inputs]
    pipelines = [p.name for p in suite.pipelines]
    for i, (raw, mark) in enumerate(_items(node, "expect")):
        item = Node(raw, node.path, f"expect[{i}]", mark, SuiteError)
        item.check_keys(["scene", "pipeline", "frames", "max", "min"])
        scene = _names(item, "scene", inputs)
        pipeline = _names(item, "pipeline", pipelines)
        frames = (
            item.get("frames", int, None, choices=suite.frames or [])
            if item.has("frames")
            else None
        )
        bounds = {}
        for side in ("max", "min"):
            bounds[side] = {}
            section = item.child(side, None)
            if section is None:
                continue
            for metric in section.data:
                if metric not in METRIC_KEYS:
                    section.fail(
                        f"unknown metric {metric!r}",
                        metric,
                        at_value=False,
                        fix="metrics: " + ", ".join(METRIC_KEYS),
                    )
                bounds[side][metric] = section.get(metric, "number")
        if not bounds["max"] and not bounds["min"]:
            item.fail(
                f"expect[{i}] has neither 'max:' nor 'min:'",
                fix="add e.g. max: {texture_mse_aligned: 10}",
            )
        out.append(Expectation(scene, pipeline, frames, bounds["max"], bounds["min"], _line(mark)))
    return out


def _names(item: Node, key: str, known: list[str]) -> tuple[str, ...] | None:
    """``key: NAME`` or ``key: [NAME, ...]``, each one of ``known``; None when absent."""
    if not item.has(key):
        return None
    if isinstance(item.data[key], list):
        return tuple(
            check_value(
                v, str, f"{item.context}.{key}[{j}]", item.path, m, choices=known, error=SuiteError
            )
            for j, (v, m) in enumerate(item.items_of(key))
        )
    return (item.get(key, str, choices=known),)
