"""The test suite's own layout (issue 18, "test hygiene"): no test module imports another (shared
builders live in tests/helpers.py, tests/conftest.py or a helper module whose name does not start
with ``test_``), and the markers the suite uses are registered."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
TEST_MODULES = sorted(TESTS.glob("test_*.py"))


def imports_of_test_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) for every import of a ``test_*`` module in the file at ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
            if node.level or not node.module:  # from . import test_x
                names += [alias.name for alias in node.names]
        else:
            continue
        found += [
            (node.lineno, name)
            for name in names
            if name.split(".")[-1].startswith("test_")
            or name.startswith("tests.test_")
            or name.split(".")[0].startswith("test_")
        ]
    return found


def test_the_checker_sees_every_import_form(tmp_path):
    sample = tmp_path / "test_sample.py"
    sample.write_text(
        "import os\nimport test_a\nimport test_b as b\nfrom test_c import x\n"
        "from tests.test_d import y\nfrom . import test_e\n"
        "def f():\n    from test_f import z\n"
        "from helpers import test_like_name\nimport fuzz_support\n"
    )
    assert [name for _, name in sorted(imports_of_test_modules(sample))] == [
        "test_a",
        "test_b",
        "test_c",
        "tests.test_d",
        "test_e",
        "test_f",
    ]


@pytest.mark.parametrize("path", TEST_MODULES, ids=[p.name for p in TEST_MODULES])
def test_no_test_module_imports_another(path):
    found = imports_of_test_modules(path)
    assert not found, (
        f"{path.name} imports test modules {found}: move the shared piece into "
        "tests/helpers.py, tests/conftest.py or a helper module not named test_*"
    )


def test_the_markers_are_registered(pytestconfig):
    """slow, render and opencl are declared (pyproject.toml [tool.pytest.ini_options])."""
    markers = pytestconfig.getini("markers")
    assert {line.split(":", 1)[0].strip() for line in markers} >= {"slow", "render", "opencl"}
