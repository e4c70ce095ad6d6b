"""Count the product's long functions: how many exceed 60 and 80 lines.

Rerun with ``python tools/long_functions.py`` (``--list`` prints each long one,
longest first, with its file and whether its docstring says why it is long).
A function's length is ``end_lineno - lineno + 1`` of its ``def`` less its
docstring's lines (decorators and the docstring, examples included, are not
code; nested functions are), over every module of the product packages (tests,
benchmarks and tools are not product code).  ``--root DIR`` counts another
checkout (e.g. main's, for a before/after count).
"""
import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("caristudy_common", "generators", "stimuli", "study_app", "analysis", "caristudy")
#: a long function's docstring names its reason with this phrase
REASON = "long because"


def functions(root: Path = ROOT, packages=PACKAGES):
    """Yield (lines, "path:line", qualified name, has a reason) of every function."""
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            yield from _walk(tree, path.relative_to(root), "")


def _walk(node, path, prefix):
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = prefix + child.name
            doc = ast.get_docstring(child) or ""
            lines = child.end_lineno - child.lineno + 1
            first = child.body[0] if child.body else None
            if isinstance(first, ast.Expr) and isinstance(getattr(first, "value", None), ast.Constant) \
                    and isinstance(first.value.value, str):
                lines -= first.end_lineno - first.lineno + 1
            yield (lines, f"{path}:{child.lineno}", name,
                   REASON in " ".join(doc.lower().split()))
            yield from _walk(child, path, name + ".")
        elif isinstance(child, ast.ClassDef):
            yield from _walk(child, path, prefix + child.name + ".")
        else:
            yield from _walk(child, path, prefix)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="print every function over 60 lines")
    parser.add_argument("--root", type=Path, default=ROOT, help="checkout to count (default: this one)")
    args = parser.parse_args(argv)
    found = sorted(functions(args.root.resolve()), reverse=True)
    over60 = [f for f in found if f[0] > 60]
    over80 = [f for f in found if f[0] > 80]
    if args.list:
        for lines, where, name, reason in over60:
            print(f"{lines:4d}  {name}  {where}{'  (says why)' if reason else ''}")
    print(f"{len(found)} functions; {len(over60)} over 60 lines "
          f"({sum(f[3] for f in over60)} saying why), {len(over80)} over 80")
    return 0


if __name__ == "__main__":
    sys.exit(main())
