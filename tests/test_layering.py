"""The import layering the brief fixes: the framework at the bottom, plugins and simulator above it.

- ``difftex/`` (the framework) imports no plugin and no simulator module: it knows nothing of SIFT
  or Mitsuba, and reaches stages, captures and renderers only through entry points.
- ``plugins/`` imports no simulator module and nothing that reads YAML (plugins know nothing of
  YAML: their parameters arrive typed and checked).
- ``simulator/`` imports no plugin: its ground truth stays independent of what it measures.
- No import cycle among the framework's own modules at module level (a cycle there means an
  import order that works by accident).

Imports are read from the source with :mod:`ast`, function-level ones included, so a lazy import
cannot hide a layering break.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: source folder -> the installed package it becomes (pyproject.toml's package-dir)
LAYERS = {"difftex": "difftex", "plugins": "difftex.plugins", "simulator": "difftex.simulator"}


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    parts[0] = LAYERS[parts[0]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, *, top_level_only: bool = False) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            found.add(stem)
            found.update(f"{stem}.{alias.name}" for alias in node.names)
    return found


def sources(folder: str) -> list[Path]:
    return sorted(p for p in (REPO / folder).rglob("*.py") if "__pycache__" not in p.parts)


def breaks(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    return [
        f"{p.relative_to(REPO)} imports {name}"
        for p in sources(folder)
        for name in sorted(imports_of(p))
        if any(name == f or name.startswith(f + ".") for f in forbidden)
    ]


def test_the_sources_are_where_the_layers_say():
    for folder in LAYERS:
        assert len(sources(folder)) >= 5, folder


def test_framework_imports_no_plugin_and_no_simulator():
    assert (
        breaks(
            "difftex",
            ("difftex.plugins", "difftex.simulator", "plugins", "simulator", "mitsuba", "drjit"),
        )
        == []
    )


def test_plugins_import_no_simulator_and_no_yaml():
    assert (
        breaks(
            "plugins",
            (
                "difftex.simulator",
                "simulator",
                "yaml",
                "difftex.yamlio",
                "difftex.pipeline",
                "difftex.cli",
                "mitsuba",
                "drjit",
            ),
        )
        == []
    )


def test_simulator_imports_no_plugin():
    assert breaks("simulator", ("difftex.plugins", "plugins")) == []


def test_the_checker_sees_a_break():
    """The checker itself: a plugin import planted in a framework-like file is reported."""
    planted = REPO / "difftex" / "_layering_probe.py"
    try:
        planted.write_text("def f():\n    from .plugins.fit import stage\n", encoding="utf-8")
        assert breaks("difftex", ("difftex.plugins",)) == [
            "difftex/_layering_probe.py imports difftex.plugins.fit",
            "difftex/_layering_probe.py imports difftex.plugins.fit.stage",
        ]
    finally:
        planted.unlink()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


@pytest.mark.parametrize("folder", sorted(LAYERS))
def test_no_module_level_import_cycle(folder):
    modules = {module_name(p): p for p in sources(folder)}
    # a module's own parent packages are initialised before it by Python itself: not a cycle
    graph = {
        name: {
            m
            for m in imports_of(path, top_level_only=True)
            if m in modules and m != name and not name.startswith(m + ".")
        }
        for name, path in modules.items()
    }
    assert _cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
