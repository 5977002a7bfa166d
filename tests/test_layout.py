"""The package layout: ``nearrigid`` never imports ``pipeline`` or Open3D, no import cycle, ``io`` never imports ``qa``, small modules and functions.

Every import counts, module level and inside functions alike: a cycle through a lazy import still
ties two modules together, and the one-way line between the algorithm and the pipeline is the point.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("nearrigid", "pipeline")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Our modules that ``name`` imports (``from . import x`` resolved to ``pkg.x`` when that is a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            targets = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in known else stem for a in node.names]
        else:
            continue
        for t in targets:
            # a submodule import also runs its packages' __init__; the deepest known module is the edge
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(m, p, known) for m, p in mods.items()}


def test_the_graph_sees_lazy_and_relative_imports():
    g = _graph()
    assert "pipeline.batch" in g["pipeline.cli"]  # `from . import batch` inside a function
    assert "pipeline.options" in g["pipeline.batch"]
    assert "pipeline.segment_job" in g["pipeline.batch.task"] and "pipeline.io.clips" in g["pipeline.segment_job"]


def test_no_import_cycle():
    g = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)


def test_algorithm_never_imports_the_pipeline_or_open3d():
    for name, path in _modules().items():
        if not name.startswith("nearrigid"):
            continue
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            for mod in mods:
                assert not mod.startswith(("pipeline", "open3d")), f"{name} imports {mod}"


MAX_MODULE_LINES = 450
MAX_FUNCTION_CODE_LINES = 60


def _code_lines(path: Path) -> dict[str, int]:
    """Lines of code of every function in ``path``, by qualified name: docstrings, comments and blank lines not counted."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text, str(path))
    docstring_lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                docstring_lines.update(range(first.lineno, first.end_lineno + 1))

    def count(node: ast.AST) -> int:
        return sum(
            1
            for i in range(node.lineno, node.end_lineno + 1)
            if i not in docstring_lines and lines[i - 1].strip() and not lines[i - 1].strip().startswith("#")
        )

    found: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found[prefix + child.name] = count(child)
                visit(child, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def test_the_line_counter_skips_docstrings_comments_and_blank_lines(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        'def f(x):\n    """Doc.\n\n    More.\n    """\n    # a comment\n\n    y = x  # trailing\n'
        '    s = """not a\n    docstring"""\n    return y\n\n\nclass C:\n    def g(self):\n        return 1\n'
    )
    assert _code_lines(src) == {"f": 5, "C.g": 2}


def test_no_source_module_over_450_lines():
    long = {
        name: n for name, path in _modules().items() if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_function_over_60_lines_of_code():
    long = {
        f"{name}.{fn}": n
        for name, path in _modules().items()
        for fn, n in _code_lines(path).items()
        if n > MAX_FUNCTION_CODE_LINES
    }
    assert not long, f"functions over {MAX_FUNCTION_CODE_LINES} lines of code: {long}"


def test_io_never_imports_qa():
    g = _graph()
    bad = {m: sorted(n for n in deps if n.startswith("pipeline.qa")) for m, deps in g.items() if m.startswith("pipeline.io")}
    bad = {m: deps for m, deps in bad.items() if deps}
    assert not bad, f"pipeline.io imports pipeline.qa: {bad}"
