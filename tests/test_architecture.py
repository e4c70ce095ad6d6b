"""The layers of docs/architecture.md, checked on every import of the source tree.

An AST walk over every module of the packages, imports inside functions
included: a part may import only the packages its layer allows.
"""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FLOOR = "caristudy_common"
PARTS = ("generators", "stimuli", "study_app", "analysis")
CEILING = "caristudy"
PACKAGES = (FLOOR, *PARTS, CEILING)
#: which of our packages each package may import (itself always)
ALLOWED = {
    FLOOR: set(),
    "generators": {FLOOR},
    "stimuli": {FLOOR, "generators"},
    "study_app": {FLOOR},
    "analysis": {FLOOR},
    CEILING: {FLOOR, *PARTS},
}


def _imports(path: Path):
    """(line, top-level package) of every absolute import in one file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) \
                in ("import_module", "__import__") and node.args \
                and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            yield node.lineno, node.args[0].value.split(".")[0]


def arrows_against_the_layers():
    bad = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for line, top in _imports(path):
                if top in PACKAGES and top != package and top not in ALLOWED[package]:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {top}")
    return bad


def test_imports_run_one_way():
    assert arrows_against_the_layers() == []


def test_the_check_sees_imports_inside_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from stimuli.render import render\n"
                      "    importlib.import_module('study_app.db')\n")
    assert [top for _, top in _imports(module)] == ["stimuli", "study_app"]


@pytest.mark.parametrize("package", PACKAGES)
def test_every_package_is_walked(package):
    assert any((ROOT / package).rglob("*.py")), package
