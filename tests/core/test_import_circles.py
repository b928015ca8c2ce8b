"""No two modules of the core import each other (issue 25 item 5), counting the imports inside functions
too (a lazy import hides a circle, it does not remove it); imports under ``TYPE_CHECKING`` do not run."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "evidential_fusion"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _under_type_checking(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports anywhere in its code (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if _under_type_checking(node, parents):
            continue
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base]) if base else ".".join(anchor)
            for alias in node.names:  # `from pkg import module` imports the module; `from m import x`, m
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    return {module for module in found if module in known and module != name}


def test_resolving_imports_finds_a_circle_where_there_is_one(tmp_path):
    # the control: two files that import each other inside functions are found
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        (tmp_path / PACKAGE).mkdir()
        (tmp_path / PACKAGE / "a.py").write_text("def f():\n    from .b import g\n")
        (tmp_path / PACKAGE / "b.py").write_text("from evidential_fusion import a\n")
        known = {f"{PACKAGE}.a", f"{PACKAGE}.b"}
        assert imported_modules(tmp_path / PACKAGE / "a.py", known) == {f"{PACKAGE}.b"}
        assert imported_modules(tmp_path / PACKAGE / "b.py", known) == {f"{PACKAGE}.a"}
    finally:
        ROOT = saved


def test_no_two_core_modules_import_each_other():
    files = sorted((ROOT / PACKAGE).rglob("*.py"))
    known = {module_name(path) for path in files}
    imports = {module_name(path): imported_modules(path, known) for path in files}
    circles = {frozenset({a, b}) for a, targets in imports.items() for b in targets if a in imports.get(b, set())}
    assert not circles, sorted(sorted(pair) for pair in circles)
