"""The layers of docs/architecture.md, checked on every import of the source tree.

An AST walk over every module of the packages, imports inside functions
included: a part may import only the packages its layer allows, and the
modules inside a package import one another without a circle (a circle
hidden in function-level imports still ties the modules together: neither can
be read, tested or moved without the other).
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


def _module_names(root: Path, packages) -> dict:
    """{dotted module name: (path, is a package's __init__)} of every module under ``packages``."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_init = parts[-1] == "__init__"
            modules[".".join(parts[:-1] if is_init else parts)] = (path, is_init)
    return modules


def _module_imports(name: str, path: Path, is_init: bool, modules: dict):
    """The modules of ``modules`` that one module imports (inside functions too; relative
    imports resolved; ``from package import submodule`` is an arrow to the submodule)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in modules:
                    yield alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_init else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                if f"{source}.{alias.name}" in modules:
                    yield f"{source}.{alias.name}"
                elif source in modules:
                    yield source


def import_circles(root: Path = ROOT, packages=PACKAGES) -> list:
    """Every import circle among the modules of ``packages``: a sorted list of its modules per circle
    (Tarjan's strongly connected components of the module graph, of more than one module)."""
    modules = _module_names(root, packages)
    graph = {name: sorted(set(_module_imports(name, *modules[name], modules)) - {name}) for name in modules}
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return sorted(circles)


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


def test_no_import_circle_inside_a_part():
    assert import_circles() == []


def test_a_planted_circle_is_found(tmp_path):
    """A circle through a function-level import and a relative one is found; a package's
    ``__init__`` importing its submodules (which import their siblings) is not a circle."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from pkg.a import f\n")
    (pkg / "a.py").write_text("from pkg.sub.b import g\n\ndef f():\n    return g()\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def g():\n    from ..c import h\n    return h()\n")
    (pkg / "c.py").write_text("import pkg.lonely\n\ndef h():\n    return 1\n")
    (pkg / "lonely.py").write_text("")
    assert import_circles(tmp_path, ("pkg",)) == []
    (pkg / "c.py").write_text("import pkg.lonely\n\ndef h():\n    from pkg import a\n    return a\n")
    assert import_circles(tmp_path, ("pkg",)) == [["pkg.a", "pkg.c", "pkg.sub.b"]]


def test_the_check_sees_imports_inside_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from stimuli.render import render\n"
                      "    importlib.import_module('study_app.db')\n")
    assert [top for _, top in _imports(module)] == ["stimuli", "study_app"]


@pytest.mark.parametrize("package", PACKAGES)
def test_every_package_is_walked(package):
    assert any((ROOT / package).rglob("*.py")), package
