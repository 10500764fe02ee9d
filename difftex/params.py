"""Typed stage parameters.

A stage declares its parameters as :class:`Param` objects; the pipeline loader validates every
``with:`` value and every ``--set`` override against them, so a typo or a wrong type is an error
at load time with the file position, never a surprise inside a stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from .errors import PipelineError
from .yamlio import check_value, loads_yaml

_TYPES = {"int": int, "float": float, "bool": bool, "str": str, "list": list, "dict": dict}
#: bound of int parameters that declare none: stages hand them to numpy and OpenCV as C ints,
#: where a larger value is an OverflowError (a crash), not a message
INT_LIMIT = 2**31 - 1


class ParamConflict(ValueError):
    """Values that each pass their :class:`Param` check but not together (a product of two
    parameters bounded by time or memory). A stage raises it from its optional classmethod
    ``check_params(params)``, which the pipeline loader calls once every value (the ``--set``
    overrides included) is checked, and turns it into a :class:`PipelineError` at the stage's
    line: exit 2 at load time. ``fix`` says what to change."""

    def __init__(self, message: str, fix: str | None = None):
        super().__init__(message)
        self.fix = fix


class StageConfig:
    """Base of a stage's typed config (a dataclass whose fields are parameter names):
    ``Config.from_params(ctx.params)`` reads the stage's validated params into it, so the
    functions a stage calls take one typed object instead of a dict."""

    @classmethod
    def from_params(cls, params: dict):
        """The config of a stage's validated params (extra ones, such as OpenCL's, ignored)."""
        return cls(**{f.name: params[f.name] for f in fields(cls)})


def check_product(params: dict, names: tuple[str, ...], maximum: float, what: str) -> None:
    """Raise :class:`ParamConflict` when the product of ``params[name]`` for ``names`` exceeds
    ``maximum``; a null (automatic) value is not known at load time and is skipped. ``what``
    names the product in the message ("annealing steps")."""
    values = [params[name] for name in names if params.get(name) is not None]
    if len(values) < 2:
        return
    product = 1
    for value in values:
        product *= value
    if product > maximum:
        shown = " x ".join(
            f"{name} {params[name]:g}" for name in names if params.get(name) is not None
        )
        raise ParamConflict(
            f"{shown} = {product:g} {what}, more than the {maximum:g} the "
            f"stage can do in reasonable time and memory",
            fix=f"lower {' or '.join(names)} so that the product is at most {maximum:g}",
        )


@dataclass(frozen=True)
class Param:
    """One parameter: ``Param("count", "int", 30, "frames to select", minimum=1)``.

    ``type`` is one of int, float, bool, str, list, dict; ``choices`` restricts a str;
    ``nullable`` allows ``null`` (meaning "automatic" where the doc says so).
    """

    name: str
    type: str
    default: Any
    doc: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple | None = None
    nullable: bool = False
    items: str | None = field(default=None)  # element type of a list

    def __post_init__(self):
        if self.type not in _TYPES:
            raise ValueError(f"Param {self.name}: unknown type {self.type!r}")

    def kinds(self) -> tuple:
        kind = _TYPES[self.type]
        return (kind, type(None)) if self.nullable else (kind,)

    def check(self, value, name: str, path: str, mark) -> Any:
        """Validate ``value``; raises :class:`PipelineError` at ``path:mark``."""
        minimum, maximum = self.minimum, self.maximum
        if self.type == "int":
            minimum = -INT_LIMIT if minimum is None else minimum
            maximum = INT_LIMIT if maximum is None else maximum
        value = check_value(
            value,
            self.kinds(),
            name,
            path,
            mark,
            minimum=minimum,
            maximum=maximum,
            choices=self.choices,
            error=PipelineError,
        )
        if self.type == "list" and value is not None and self.items:
            kind = _TYPES[self.items]
            value = [
                check_value(v, kind, f"{name}[{i}]", path, mark, error=PipelineError)
                for i, v in enumerate(value)
            ]
        return value

    def parse_text(self, text: str, name: str, path: str) -> Any:
        """Parse a ``--set`` value (YAML scalar syntax) and validate it."""
        if self.type == "str":
            try:
                value = loads_yaml(text, path)
            except Exception:
                value = text
            if not isinstance(value, str) and not (value is None and self.nullable):
                value = text
        else:
            try:
                value = loads_yaml(text, path)
            except Exception:
                raise PipelineError(
                    f"cannot parse {name}={text!r}", path, fix=f"give {name} as {self.type}"
                ) from None
        return self.check(value, name, path, None)

    def describe(self) -> str:
        extra = []
        if self.choices:
            extra.append("one of " + "|".join(map(str, self.choices)))
        if self.minimum is not None:
            extra.append(f">= {self.minimum}")
        if self.maximum is not None:
            extra.append(f"<= {self.maximum}")
        tail = f" [{', '.join(extra)}]" if extra else ""
        return f"{self.name} ({self.type}, default {self.default!r}){tail}: {self.doc}"
