"""Randomised scene families in suite files (docs/bench.md, "Scene families").

A suite's scene entry may carry ``vary:`` (dotted scene keys, each drawn from a distribution)
and ``seeds: {train: [...], heldout: [...]}``. The entry then stands for one scene per seed,
named ``<name>-s<seed>``, with the scene's ``seed`` set to that seed and every varied key drawn
afresh. Why: a benchmark made of a handful of fixed scenes is overfitted by whoever tunes
against it; a family gives as many scenes as there are seeds, and the held-out seeds are scenes
nobody looked at while tuning.

Draws are deterministic and independent of Python's ``hash()`` (salted per process): a numpy
Generator seeded from the SHA-256 of (entry name, seed) draws the keys in the order the suite
writes them. The same suite therefore gives the same scenes on every machine and in every
worker; changing the entry's name, the order of its ``vary:`` keys or adding one changes the
draws of that entry (a new family, in effect).

The varied values are checked against the scene schema when the suite is loaded (through the
``difftex_scene`` validator's module, so the framework never imports the simulator itself): a
wrong key or an out-of-range draw fails at the ``vary:`` key's line in the suite.
"""

from __future__ import annotations

import hashlib
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

import numpy as np

from difftex.errors import YamlError
from difftex.yamlio import Node, check_value

#: the distributions a ``vary:`` key may take
DISTRIBUTIONS = ("uniform", "log_uniform", "choice")
#: the splits a family's seeds belong to, in the order summary.md shows them
SPLITS = ("heldout", "train")
#: what ``difftex bench --split`` accepts
SPLIT_CHOICES = ("train", "heldout", "all")
#: significant digits a drawn number keeps (readable in results.json, the same everywhere)
DIGITS = 6
#: the validators entry point whose module loads scene files (the simulator's)
SCENE_VALIDATOR = "difftex_scene"


@dataclass(frozen=True)
class Vary:
    """One varied scene key: its distribution and the values that parametrise it."""

    key: str
    kind: str  # one of DISTRIBUTIONS
    values: tuple  # (lo, hi) for the ranges, the candidates for choice
    mark: tuple  # (line, column) of the key in the suite

    def draw(self, rng: np.random.Generator):
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        lo, hi = self.values
        if self.kind == "log_uniform":
            value = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        else:
            value = rng.uniform(lo, hi)
        return float(f"{value:.{DIGITS}g}")


def parse_vary(item: Node) -> list[Vary]:
    """The entry's ``vary:`` mapping, each key checked for form (not yet against the schema)."""
    section = item.child("vary")
    out = []
    for key, spec in section.data.items():
        mark = section.key_mark(key)
        if not isinstance(key, str) or not all(key.split(".")):
            section.fail(
                f"{section.context} key {key!r} is not a dotted scene key",
                key,
                at_value=False,
                fix="write e.g. material.specular.roughness: {uniform: [0.05, 0.3]}",
            )
        if key == "seed":
            section.fail(
                f"{section.context}.seed cannot be varied: the family's seeds set it",
                key,
                at_value=False,
                fix="list the seeds under 'seeds:'",
            )
        if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
            section.fail(
                f"{section.context}.{key} must be one of {{uniform: [lo, hi]}}, "
                "{log_uniform: [lo, hi]} or {choice: [...]}",
                key,
                fix="write e.g. {uniform: [0.8, 1.6]}",
            )
        dist = Node(
            spec, section.path, f"{section.context}.{key}", section.value_mark(key), section.error
        )
        kind = next(iter(spec))
        values = tuple(v for v, _ in dist.items_of(kind))
        where = dist.value_mark(kind)
        name = f"{dist.context}.{kind}"
        if kind == "choice":
            if not values:
                dist.fail(f"{name} is empty", kind, fix="list at least one value")
            for j, v in enumerate(values):
                if isinstance(v, dict):
                    dist.fail(
                        f"{name}[{j}] must be a value or a list, not a mapping",
                        kind,
                        fix="vary each key of a section on its own",
                    )
        else:
            if len(values) != 2:
                dist.fail(f"{name} must be [lo, hi]", kind, fix="write two numbers")
            lo, hi = (
                check_value(v, float, f"{name}[{j}]", dist.path, where, error=section.error)
                for j, v in enumerate(values)
            )
            if lo > hi:
                dist.fail(f"{name} must be [lo, hi] with lo <= hi", kind)
            if kind == "log_uniform" and lo <= 0:
                dist.fail(f"{name} must be positive", kind, fix="use uniform for ranges with 0")
            values = (float(lo), float(hi))
        out.append(Vary(key, kind, values, mark))
    if not out:
        section.fail(f"{section.context} is empty", fix="vary at least one key, or remove 'vary:'")
    return out


def parse_seeds(item: Node) -> list[tuple[int, str]]:
    """``seeds: {train: [...], heldout: [...]}`` as (seed, split) pairs, train first."""
    section = item.child("seeds")
    section.check_keys(["train", "heldout"])
    out: list[tuple[int, str]] = []
    seen: dict[int, str] = {}
    for split in ("train", "heldout"):
        if not section.has(split) or section.data[split] is None:
            continue
        for j, (v, m) in enumerate(section.items_of(split)):
            seed = check_value(
                v, int, f"{section.context}.{split}[{j}]", section.path, m, minimum=0,
                maximum=2**31 - 1, error=section.error,
            )  # fmt: skip
            if seed in seen:
                raise section.error(
                    f"seed {seed} is listed twice (in {seen[seed]} and {split})",
                    section.path,
                    *m,
                    fix="give every seed of a family once: a held-out seed must not be trained on",
                )
            seen[seed] = split
            out.append((seed, split))
    if not out:
        section.fail(
            f"{section.context} lists no seed", fix="write e.g. {train: [1], heldout: [101]}"
        )
    return out


def family_rng(name: str, seed: int) -> np.random.Generator:
    """The Generator of one family member: from a stable hash of (entry name, seed)."""
    digest = hashlib.sha256(f"difftex-family\0{name}\0{seed}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def draw(varies: list[Vary], name: str, seed: int) -> dict:
    """The varied keys' values for one seed, drawn in the order the suite writes them."""
    rng = family_rng(name, seed)
    return {v.key: v.draw(rng) for v in varies}


def member_name(name: str, seed: int) -> str:
    return f"{name}-s{seed}"


# --------------------------------------------------------------------------- schema check


def scene_loader() -> Callable | None:
    """``load_scene(path, values=...)`` of the installed scene validator's module, or None
    when no simulator is installed (the values are then checked only when rendered)."""
    for ep in metadata.entry_points(group="difftex.validators"):
        if ep.name != SCENE_VALIDATOR:
            continue
        try:
            module = importlib.import_module(ep.module)
        except Exception:
            return None
        return getattr(module, "load_scene", None)
    return None


def check_member(
    loader: Callable,
    scene_path,
    base_sets: dict,
    drawn: dict,
    varies: list[Vary],
    item: Node,
    member: str,
) -> None:
    """Load the scene with the member's values; an error is raised at the ``vary:`` key (or
    the entry) that causes it, as a suite error with the suite's file:line:column."""
    try:
        loader(scene_path, values={**base_sets, **drawn})
        return
    except YamlError as whole:
        failure = whole
    try:
        loader(scene_path, values=base_sets)
    except YamlError as exc:
        failure = exc
        varies = []  # the entry's own values (set:, the seed) are wrong, not a draw
    for v in varies:  # which key: each on its own over the entry's own values
        try:
            loader(scene_path, values={**base_sets, v.key: drawn[v.key]})
        except YamlError as exc:
            raise item.error(
                f"scene {member!r}: vary {v.key} = {drawn[v.key]!r}: {exc.message}",
                item.path,
                *v.mark,
                fix=exc.fix or "check the key against docs/simulator.md and the range",
            ) from None
    raise item.error(
        f"scene {member!r}: {failure.message}",
        item.path,
        *item.mark,
        fix=failure.fix or "fix the scene file, its 'set:' or 'vary:' values",
    ) from None
