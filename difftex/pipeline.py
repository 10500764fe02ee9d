"""Pipeline files, version 1.

```yaml
difftex_pipeline: 1
name: default
description: the paper's method        # optional
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.sift
    inputs: {selection: select}         # optional explicit wiring: slot -> stage id[.slot]
```

An input slot that is not wired explicitly takes the output of the same name from the nearest
earlier stage (``capture`` comes from the capture itself), so swapping a stage is a one-line
change of ``use:``. Everything is checked here, before anything runs: unknown keys, unknown
plugins (with "did you mean"), parameter types and ranges, wiring, cycles. ``--set`` overrides
(:func:`apply_overrides`) go through the same checks; then a stage's optional classmethod
``check_params(params)`` checks values that are bounded together (:class:`~.params.ParamConflict`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .artifacts import Quad
from .errors import DifftexError, PipelineError
from .params import ParamConflict
from .registry import Registry, default_registry
from .stage import Stage
from .yamlio import INT64_MAX as SEED_MAX
from .yamlio import Node, did_you_mean, load_yaml, loads_yaml

SOURCE = "capture"  # the pseudo-stage that provides the Capture
#: the stage ``--corners`` puts in place of the fitter (its ``corners`` param takes the quad)
MANUAL_FITTER = "fitter.manual"
CORNERS_FLAG = "--corners"
_ID_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
# a pipeline name becomes a folder name: no slash, no NUL, not '.' or '..', within NAME_MAX
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def _label(stem: str) -> str:
    """The default name, from the file's stem: any other character becomes '_'."""
    label = re.sub(r"[^A-Za-z0-9._-]", "_", stem).lstrip("._-")[:64]
    return label or "pipeline"


@dataclass
class StageSpec:
    id: str
    use: str
    cls: type[Stage]
    params: dict[str, Any]
    inputs: dict[str, tuple[str, str]]  # slot -> (stage id or "capture", output slot)
    explicit_inputs: dict[str, str] = field(default_factory=dict)
    mark: tuple[int | None, int | None] = (None, None)


@dataclass
class Pipeline:
    path: Path
    name: str
    seed: int
    stages: list[StageSpec]
    description: str = ""

    def stage(self, stage_id: str) -> StageSpec:
        for spec in self.stages:
            if spec.id == stage_id:
                return spec
        raise KeyError(stage_id)

    def order(self) -> list[StageSpec]:
        """Stages in dependency order (file order among independent stages)."""
        return _topological(self)


def load_pipeline(
    path: str | Path,
    registry: Registry | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    corners=None,
) -> Pipeline:
    """Load, validate and wire a pipeline file; with ``corners`` (``--corners``: text, a file
    or 8 numbers) replace its segment and fit stages (:func:`use_corners`); then apply the
    ``--set`` overrides (so ``--set fit.aspect=1.5`` reaches the manual fitter)."""
    registry = registry or default_registry()
    path = Path(path)
    data = load_yaml(path)
    node = Node(data, path, error=PipelineError)
    if "difftex_pipeline" not in node.data:
        node.fail(
            "not a difftex pipeline: 'difftex_pipeline: 1' is missing",
            fix="start the file with 'difftex_pipeline: 1'",
        )
    node.check_keys(
        ["difftex_pipeline", "name", "description", "seed", "stages"],
        required=["difftex_pipeline", "stages"],
    )
    version = node.get("difftex_pipeline", int)
    if version != 1:
        node.fail(
            f"unsupported pipeline version {version}",
            "difftex_pipeline",
            fix="this difftex reads difftex_pipeline: 1",
        )
    name = node.get("name", str, _label(path.stem))
    if not _NAME_RE.fullmatch(name):
        node.fail(
            f"pipeline name {name[:40]!r}{'...' if len(name) > 40 else ''} is not a plain "
            f"label (it names the run folder runs/<name>-<time>)",
            "name",
            fix="use 1 to 64 letters, digits, '.', '_' or '-', starting with a letter or "
            "digit, e.g. 'name: my-pipeline'",
        )
    seed = node.get("seed", int, 0, minimum=0, maximum=SEED_MAX)
    description = node.get("description", str, "")
    items = node.items_of("stages")
    if not items:
        node.fail("the pipeline has no stages", "stages", fix="list at least one stage")
    specs: list[StageSpec] = []
    ids: dict[str, tuple] = {}
    for i, (item, mark) in enumerate(items):
        snode = Node(item, path, f"stages[{i}]", mark, PipelineError)
        snode.check_keys(["id", "use", "with", "inputs"], required=["use"])
        use = snode.get("use", str)
        stage_id = snode.get("id", str, use.split(".")[0])
        if not _ID_RE.match(stage_id) or stage_id == SOURCE:
            snode.fail(
                f"stage id {stage_id!r} is not a valid id",
                "id",
                fix="use letters, digits, '_' or '-' (and not 'capture')",
            )
        if stage_id in ids:
            snode.fail(
                f"stage id {stage_id!r} is used twice (first at line {ids[stage_id][0]})",
                "id" if snode.has("id") else "use",
                fix="give each stage a unique 'id:'",
            )
        ids[stage_id] = snode.key_mark("id" if snode.has("id") else "use")
        if use not in registry:
            broken = registry.broken.get(use)
            if broken:
                snode.fail(
                    f"stage plugin {use!r} is installed but failed to load ({broken})",
                    "use",
                    fix="reinstall the plugin's distribution",
                )
            snode.fail(
                registry.unknown(use),
                "use",
                fix="run 'difftex plugins' to list the installed stages",
            )
        cls = registry.get(use)
        params = _check_params(cls, snode, path, f"{stage_id}")
        explicit: dict[str, str] = {}
        wiring = snode.child("inputs", None)
        if wiring is not None:
            for slot in wiring.data:
                if slot not in cls.inputs:
                    wiring.fail(
                        f"{use} has no input {slot!r}{did_you_mean(slot, cls.inputs)}",
                        slot,
                        at_value=False,
                        fix="inputs: " + ", ".join(cls.inputs)
                        if cls.inputs
                        else "this stage takes no inputs",
                    )
                explicit[slot] = wiring.get(slot, str)
        specs.append(StageSpec(stage_id, use, cls, params, {}, explicit, snode.mark))
    pipeline = Pipeline(path, name, seed, specs, description)
    _wire(pipeline)
    if corners is not None:
        use_corners(pipeline, parse_corners(corners), registry)
    if overrides:
        apply_overrides(pipeline, overrides)
    for spec in pipeline.stages:
        _check_together(spec, path)
    _topological(pipeline)
    return pipeline


def _check_together(spec: StageSpec, path: Path) -> None:
    """The stage's ``check_params`` hook (if it has one): bounds that span several parameters,
    checked once the overrides are applied; a :class:`ParamConflict` is exit 2 at the stage."""
    check = getattr(spec.cls, "check_params", None)
    if check is None:
        return
    try:
        check(spec.params)
    except ParamConflict as exc:
        raise PipelineError(
            f"stage {spec.id!r} ({spec.use}): {exc}", path, *spec.mark, fix=exc.fix
        ) from None


def _check_params(cls: type[Stage], snode: Node, path: Path, stage_id: str) -> dict[str, Any]:
    params = cls.defaults()
    with_node = snode.child("with", None)
    if with_node is None:
        return params
    known = [p.name for p in cls.params]
    for key in with_node.data:
        if key not in known:
            with_node.fail(
                f"{cls.name} has no parameter {key!r}{did_you_mean(key, known)}",
                key,
                at_value=False,
                fix=("parameters: " + ", ".join(known))
                if known
                else "this stage takes no parameters",
            )
        param = cls.param(key)
        params[key] = param.check(
            with_node.data[key], f"{stage_id}.{key}", str(path), with_node.value_mark(key)
        )
    return params


def _wire(pipeline: Pipeline) -> None:
    """Resolve every input slot to (producer id, output slot), checking artifact types."""
    path = str(pipeline.path)
    by_id = {spec.id: spec for spec in pipeline.stages}
    from .capture import Capture  # local: capture imports cv2, keep pipeline import light

    for i, spec in enumerate(pipeline.stages):
        line, col = spec.mark
        for slot, want in spec.cls.inputs.items():
            ref = spec.explicit_inputs.get(slot)
            if ref is not None:
                producer, _, out_slot = ref.partition(".")
                out_slot = out_slot or slot
                if producer == SOURCE:
                    if not (isinstance(want, type) and issubclass(Capture, want)):
                        raise PipelineError(
                            f"stage {spec.id!r} input {slot!r} needs "
                            f"{want.__name__}, the capture is not one",
                            path,
                            line,
                            col,
                            fix="wire it to a stage that produces it",
                        )
                    spec.inputs[slot] = (SOURCE, SOURCE)
                    continue
                if producer not in by_id:
                    raise PipelineError(
                        f"stage {spec.id!r} input {slot!r} is wired to unknown "
                        f"stage {producer!r}{did_you_mean(producer, by_id)}",
                        path,
                        line,
                        col,
                        fix="name an existing stage id",
                    )
                if producer == spec.id:
                    raise PipelineError(
                        f"stage {spec.id!r} input {slot!r} is wired to itself",
                        path,
                        line,
                        col,
                        fix="wire it to another stage",
                    )
                outputs = by_id[producer].cls.outputs
                if out_slot not in outputs:
                    raise PipelineError(
                        f"stage {producer!r} ({by_id[producer].use}) has no "
                        f"output {out_slot!r}{did_you_mean(out_slot, outputs)}",
                        path,
                        line,
                        col,
                        fix="outputs: " + ", ".join(outputs),
                    )
                _check_type(outputs[out_slot], want, spec, slot, producer, path)
                spec.inputs[slot] = (producer, out_slot)
                continue
            if slot == SOURCE:
                spec.inputs[slot] = (SOURCE, SOURCE)
                continue
            found = None
            for earlier in reversed(pipeline.stages[:i]):
                if slot in earlier.cls.outputs:
                    found = earlier
                    break
            if found is None:
                raise PipelineError(
                    f"stage {spec.id!r} ({spec.use}) needs input {slot!r} "
                    f"({getattr(want, '__name__', want)}) but no earlier stage "
                    f"produces it",
                    path,
                    line,
                    col,
                    fix=f"add a stage that outputs {slot!r} before it, or wire "
                    f"it with 'inputs: {{{slot}: STAGE_ID}}'",
                )
            _check_type(found.cls.outputs[slot], want, spec, slot, found.id, path)
            spec.inputs[slot] = (found.id, slot)


def _check_type(have, want, spec: StageSpec, slot: str, producer: str, path: str) -> None:
    if isinstance(have, type) and isinstance(want, type) and not issubclass(have, want):
        line, col = spec.mark
        raise PipelineError(
            f"stage {spec.id!r} input {slot!r} needs {want.__name__} but stage "
            f"{producer!r} gives {have.__name__}",
            path,
            line,
            col,
            fix="wire it to a stage that produces the right artifact",
        )


def _topological(pipeline: Pipeline) -> list[StageSpec]:
    by_id = {spec.id: spec for spec in pipeline.stages}
    state: dict[str, int] = {}
    order: list[StageSpec] = []

    def visit(spec: StageSpec, chain: list[str]):
        if state.get(spec.id) == 2:
            return
        if state.get(spec.id) == 1:
            cycle = " -> ".join(chain[chain.index(spec.id) :] + [spec.id])
            raise PipelineError(
                f"the stage wiring has a cycle: {cycle}",
                pipeline.path,
                *spec.mark,
                fix="remove one of the explicit inputs",
            )
        state[spec.id] = 1
        for producer, _ in spec.inputs.values():
            if producer != SOURCE:
                visit(by_id[producer], chain + [spec.id])
        state[spec.id] = 2
        order.append(spec)

    for spec in pipeline.stages:
        visit(spec, [])
    return order


def apply_overrides(pipeline: Pipeline, overrides) -> None:
    """Apply ``id.param=value`` (or ``seed=N``) strings with the pipeline's own validation."""
    for text in overrides:
        where = f"--set {text}"
        key, sep, value = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise PipelineError(
                f"override {text!r} is not KEY=VALUE", where, fix="write --set STAGE_ID.PARAM=VALUE"
            )
        if key == "seed":
            try:
                seed = loads_yaml(value, where)
            except Exception:
                seed = None
            if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= SEED_MAX:
                raise PipelineError(
                    f"seed must be a non-negative integer of at most {SEED_MAX}, "
                    f"not {value[:40]!r}",
                    where,
                    fix="write --set seed=N",
                )
            pipeline.seed = seed
            continue
        stage_id, dot, param = key.partition(".")
        ids = [s.id for s in pipeline.stages]
        if not dot or not param:
            raise PipelineError(
                f"override key {key!r} must be STAGE_ID.PARAM",
                where,
                fix=f"stage ids in {pipeline.path.name}: {', '.join(ids)}",
            )
        if stage_id not in ids:
            raise PipelineError(
                f"no stage with id {stage_id!r} in {pipeline.path}{did_you_mean(stage_id, ids)}",
                where,
                fix=f"stage ids: {', '.join(ids)}",
            )
        spec = pipeline.stage(stage_id)
        known = [p.name for p in spec.cls.params]
        if param not in known:
            raise PipelineError(
                f"{spec.use} has no parameter {param!r}{did_you_mean(param, known)}",
                where,
                fix=("parameters: " + ", ".join(known))
                if known
                else "this stage takes no parameters",
            )
        spec.params[param] = spec.cls.param(param).parse_text(value, key, where)


# ---------------------------------------------------------------------------- --corners


def _produces(cls: type[Stage], kind: type) -> list[str]:
    """The output slots of a stage class whose artifact type is ``kind`` (or a subclass)."""
    return [
        slot
        for slot, have in cls.outputs.items()
        if isinstance(have, type) and issubclass(have, kind)
    ]


def parse_corners(value) -> list[float]:
    """The eight numbers of a ``--corners`` value: ``"x1,y1,...,x4,y4"``, a YAML or JSON file
    holding them (8 numbers, 4 ``[x, y]`` pairs, or a mapping with a ``corners`` key, such as a
    run's report.json), or already a sequence. Shape and types only; the quad's geometry is
    the manual fitter's ``check_params``. Raises :class:`PipelineError` naming the flag."""
    where = CORNERS_FLAG
    fix = (
        "give --corners=x1,y1,x2,y2,x3,y3,x4,y4 (reference-image pixels: the texture's "
        "top-left, top-right, bottom-right, bottom-left) or a .yaml/.json file holding them"
    )
    data = value
    if isinstance(value, (str, Path)):
        text = str(value).strip()
        candidate = Path(text)
        if candidate.suffix.lower() in (".yaml", ".yml", ".json"):
            where = f"{CORNERS_FLAG} {text}"
            try:
                data = load_yaml(candidate)
            except DifftexError as exc:
                raise PipelineError(
                    f"cannot read the {CORNERS_FLAG} file ({exc.message})", text, fix=exc.fix or fix
                ) from None
            if isinstance(data, dict):
                if "corners" not in data:
                    raise PipelineError(
                        f"the {CORNERS_FLAG} file has no 'corners' key", text, fix=fix
                    )
                data = data["corners"]
        else:
            try:
                data = [float(part) for part in text.split(",")]
            except ValueError:
                raise PipelineError(
                    f"{text[:60]!r} is not 8 comma-separated numbers", where, fix=fix
                ) from None
    if isinstance(data, (list, tuple)) and all(isinstance(p, (list, tuple)) for p in data):
        data = [v for pair in data for v in (pair if len(pair) == 2 else [None] * 3)]
    numbers = []
    for v in data if isinstance(data, (list, tuple)) else [None] * 9:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise PipelineError(
                f"the corners must be 8 numbers, not {str(data)[:80]}", where, fix=fix
            )
        numbers.append(float(v))
    if len(numbers) != 8:
        raise PipelineError(
            f"the corners must be 8 numbers (4 x, y pairs), not {len(numbers)}", where, fix=fix
        )
    return numbers


def use_corners(pipeline: Pipeline, corners, registry: Registry | None = None) -> Pipeline:
    """Replace the pipeline's fitting by given corners (``difftex run --corners``), in place.

    The stages are found by what they make, not by id or plugin name: every stage that outputs
    a :class:`~.artifacts.Quad` becomes :data:`MANUAL_FITTER` (same id, so ``--set`` and the
    report name it as before) with ``corners``; then every stage that only fed the replaced
    ones and makes no run product (the segmenter's :class:`~.artifacts.Mask`) is dropped, until
    none is left. Raises :class:`PipelineError` naming ``--corners`` for bad corners or a
    pipeline without a fitter."""
    registry = registry or default_registry()
    fitters = [spec for spec in pipeline.stages if _produces(spec.cls, Quad)]
    if not fitters:
        raise PipelineError(
            f"{CORNERS_FLAG}: no stage of {pipeline.path.name} outputs a quad "
            f"(the fitter that --corners replaces)",
            pipeline.path,
            fix="use a pipeline with a fit stage, e.g. pipelines/default.yaml",
        )
    if MANUAL_FITTER not in registry:
        raise PipelineError(
            f"{CORNERS_FLAG} needs the stage plugin {MANUAL_FITTER!r}, which is not installed",
            CORNERS_FLAG,
            fix="reinstall difftex",
        )
    cls = registry.get(MANUAL_FITTER)
    params = cls.defaults()
    params["corners"] = cls.param("corners").check(list(corners), CORNERS_FLAG, CORNERS_FLAG, None)
    try:
        getattr(cls, "check_params", lambda p: None)(params)
    except ParamConflict as exc:
        raise PipelineError(str(exc), CORNERS_FLAG, fix=exc.fix) from None
    old_consumers = _consumers(pipeline)
    replaced = {spec.id for spec in fitters}
    new_slot = _produces(cls, Quad)[0]
    for i, spec in enumerate(pipeline.stages):
        if spec.id in replaced:
            # keep explicit wiring of the inputs the manual fitter shares (e.g. which diffuse)
            explicit = {k: v for k, v in spec.explicit_inputs.items() if k in cls.inputs}
            pipeline.stages[i] = StageSpec(
                spec.id, MANUAL_FITTER, cls, dict(params), {}, explicit, spec.mark
            )
    for spec in pipeline.stages:  # consumers of a quad slot of another name follow the new one
        for slot, (producer, out_slot) in spec.inputs.items():
            if producer in replaced and out_slot != new_slot:
                spec.explicit_inputs[slot] = f"{producer}.{new_slot}"
    _rewire(pipeline)
    while True:
        now = _consumers(pipeline)
        dead = [
            spec
            for spec in pipeline.stages
            if spec.id not in replaced
            and old_consumers.get(spec.id)
            and not now.get(spec.id)
            and not getattr(spec.cls, "products", None)
        ]
        if not dead:
            break
        gone = {spec.id for spec in dead}
        pipeline.stages = [spec for spec in pipeline.stages if spec.id not in gone]
    _wire(pipeline)
    _topological(pipeline)
    return pipeline


def _consumers(pipeline: Pipeline) -> dict[str, set[str]]:
    """Stage id -> ids of the stages that take one of its outputs."""
    users: dict[str, set[str]] = {}
    for spec in pipeline.stages:
        for producer, _ in spec.inputs.values():
            users.setdefault(producer, set()).add(spec.id)
    return users


def _rewire(pipeline: Pipeline) -> None:
    """Wire again after a replacement: every stage's inputs resolved afresh (explicit wiring
    kept), so the dead-stage search sees who feeds the new stages."""
    for spec in pipeline.stages:
        spec.inputs = {}
    _wire(pipeline)
