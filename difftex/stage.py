"""What a stage plugin is.

A stage is a class with a name ``kind.name`` (``matcher.sift``), a one-line ``summary``, typed
``params``, the artifacts it consumes (``inputs``: slot name -> artifact class) and produces
(``outputs``), and a ``run`` method. It knows nothing of YAML, caching or output directories: the
runner validates its parameters, wires its inputs, times it, caches its outputs and writes what it
asks for through its :class:`StageContext`.

The runner knows no slot name either: a stage says which outputs become run products
(``products``: slot -> a name of :data:`difftex.products.PRODUCTS`, e.g. ``"diffuse.png"``) and
what it adds to ``report.json`` (:meth:`Stage.report_fragment`).

Example::

    class HemisphereSelector(Stage):
        name = "selector.hemisphere"
        summary = "frames whose directions cover the hemisphere evenly"
        inputs = {"capture": Capture}
        outputs = {"selection": Selection}
        params = (Param("count", "int", 30, "frames to select", minimum=1),)

        def run(self, ctx, capture):
            ...
            ctx.record["directions"] = "fibonacci"
            return {"selection": Selection(indices)}
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Iterable, Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np

from . import products as run_products
from . import run_warnings
from .artifacts import Alignment, Artifact, Scores, Selection
from .params import Param
from .run_warnings import RunWarning

T = TypeVar("T")
log = logging.getLogger("difftex")


class Stage:
    """Base class of every stage plugin."""

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    inputs: ClassVar[dict[str, type]] = {}
    outputs: ClassVar[dict[str, type]] = {}
    params: ClassVar[tuple[Param, ...]] = ()
    #: bump when the stage's results change for the same inputs (part of the cache key)
    version: ClassVar[str] = "1"
    #: outputs that become run products: slot -> product name (difftex.products.PRODUCTS);
    #: the last stage to declare a product provides it
    products: ClassVar[dict[str, str]] = {}

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Any]:
        raise NotImplementedError

    def report_fragment(self, outputs: dict[str, Artifact]) -> dict[str, Any]:
        """What this stage adds to ``report.json``, from its outputs alone (so a stage reused
        from the cache adds the same); JSON-able.

        The runner merges the fragments in stage order: dicts key by key, any other value
        replaced by a later stage's. By default, from the artifacts' types (a Selection gives
        ``frames.selected``, an Alignment ``frames.homographies``, a Scores ``frames.ncc``; both
        ``frames.used`` and reasons in ``frames.dropped``) and from the declared ``products``
        (the diffuse image's ``frames_used``, the texture's size, the quad's corners), so a
        third-party stage that returns these artifacts reports like a built-in one. Override
        to add keys (call ``super()``); return ``{}`` to contribute nothing."""
        fragment: dict[str, Any] = {}
        for slot, artifact in outputs.items():
            merge_fragment(fragment, _artifact_fragment(artifact))
            if slot in self.products:
                merge_fragment(fragment, run_products.fragment(self.products[slot], artifact))
        return fragment

    @classmethod
    def kind(cls) -> str:
        return cls.name.split(".", 1)[0]

    @classmethod
    def param(cls, name: str) -> Param:
        for p in cls.params:
            if p.name == name:
                return p
        raise KeyError(name)

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        return {p.name: p.default for p in cls.params}

    @classmethod
    def cache_context(cls, params: dict[str, Any]) -> dict[str, Any]:
        """What the stage's results depend on besides its parameters, seed, inputs and code
        (JSON-able; part of the cache key). By default the OpenCL device a stage that takes
        :mod:`difftex.opencl`'s ``device`` parameter would run on, so that results computed on
        one device (or on the reference path) are not reused on another."""
        from . import opencl

        return opencl.cache_context(cls, params)


class StageContext:
    """What a running stage may use: its parameters, seeds, a report record, progress and
    debug output. Created by the runner; tests can build one directly.

    - ``params``: validated parameters (defaults filled in)
    - ``seed``: the pipeline seed; ``rng``: a numpy Generator seeded from (seed, stage id)
    - ``record``: a JSON-able dict the stage fills with what it decided and why (report.json)
    - ``progress(items, total, desc)``: wrap a per-frame loop for the progress bar
    - ``debug(name, image)``: save a debug picture (BGR float [0,1] or uint8) if enabled
    - ``warn(msg, code=..., picture=...)``: a warning shown to the user and kept in the report
      (:mod:`difftex.run_warnings`)
    """

    def __init__(
        self,
        stage_id: str = "stage",
        params: dict | None = None,
        seed: int = 0,
        progress: Callable | None = None,
        debug_writer: Callable | None = None,
    ):
        self.stage_id = stage_id
        self.params = dict(params or {})
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, zlib.crc32(stage_id.encode())])
        self.record: dict[str, Any] = {}
        self.run_warnings: list[RunWarning] = []
        self._progress = progress
        self._debug_writer = debug_writer

    def stage_seed(self) -> int:
        """A 32-bit seed derived from the pipeline seed and the stage id (for OpenCL/OpenCV)."""
        return (self.seed * 1000003 + zlib.crc32(self.stage_id.encode())) & 0x7FFFFFFF

    def progress(
        self, items: Iterable[T], total: int | None = None, desc: str | None = None
    ) -> Iterator[T]:
        if self._progress is None:
            yield from items
        else:
            yield from self._progress(items, total, desc or self.stage_id)

    @property
    def debug_enabled(self) -> bool:
        return self._debug_writer is not None

    def debug(self, name: str, image: np.ndarray) -> None:
        if self._debug_writer is not None:
            self._debug_writer(f"{self.stage_id}-{name}", image)

    @property
    def warnings(self) -> list[str]:
        """The messages of the warnings so far."""
        return [w.message for w in self.run_warnings]

    def warn(
        self,
        message: str,
        code: str = run_warnings.STAGE,
        picture: tuple[str, np.ndarray] | None = None,
    ) -> None:
        """Warn the user: printed once by the runner (also when the stage is reused from the
        cache) and listed in report.json. ``code``: what kind of warning (a constant of
        :mod:`difftex.run_warnings`, or the stage's own); ``picture``: (name, image) that
        shows it, saved like a debug picture (so only when debug pictures are on)."""
        name = None
        if picture is not None and self.debug_enabled:
            self.debug(picture[0], picture[1])
            name = f"debug/{self.stage_id}-{picture[0]}.png"
        self.run_warnings.append(RunWarning(code, message, self.stage_id, name))
        log.debug("%s: warning: %s", self.stage_id, message)


def merge_fragment(into: dict, fragment: dict) -> dict:
    """Merge a report fragment into ``into`` (in place, returned): dicts key by key, recursively;
    any other value replaced."""
    for key, value in fragment.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            merge_fragment(into[key], value)
        else:
            into[key] = value
    return into


def _artifact_fragment(artifact: Artifact) -> dict:
    """The ``frames`` information a framework artifact carries (DESIGN.md section 3)."""
    if isinstance(artifact, Selection):
        return {"frames": {"selected": list(artifact.indices)}}
    if isinstance(artifact, Alignment):
        return {
            "frames": {
                "used": artifact.aligned,
                "homographies": {
                    str(k): np.asarray(h).tolist() for k, h in sorted(artifact.homographies.items())
                },
                "dropped": {str(k): v for k, v in artifact.dropped.items()},
            }
        }
    if isinstance(artifact, Scores):
        return {
            "frames": {
                "used": list(artifact.kept),
                "ncc": {str(k): round(float(v), 5) for k, v in sorted(artifact.ncc.items())},
                "dropped": {str(k): v for k, v in artifact.dropped.items()},
            }
        }
    return {}
