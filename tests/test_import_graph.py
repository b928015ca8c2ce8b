"""No two modules of the project import each other (issue 25 item 5), over the core ``evidential_fusion``
and the adapters ``evidential_fusion_backbones`` (the folder ``backbones/``).

Every import statement counts: inside functions and under ``TYPE_CHECKING`` too (a lazy or type-only
import hides a circle, it does not remove it). ``from package import name`` counts as importing the
package and, where ``name`` is a module, that module: a submodule imports its siblings, never its own
package, whose ``__init__`` imports it.
"""

from __future__ import annotations

import ast
from collections.abc import Collection, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Package name → its folder (pyproject's ``package-dir`` installs backbones/ as evidential_fusion_backbones).
PACKAGES = {"evidential_fusion": ROOT / "evidential_fusion", "evidential_fusion_backbones": ROOT / "backbones"}


def module_files(packages: Mapping[str, Path]) -> dict[str, Path]:
    """Module name → file, for every module of ``packages`` (package name → folder)."""
    modules: dict[str, Path] = {}
    for package, folder in packages.items():
        for path in sorted(folder.rglob("*.py")):
            parts = (package, *path.relative_to(folder).with_suffix("").parts)
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imported_modules(name: str, path: Path, known: Collection[str]) -> set[str]:
    """The modules of ``known`` that the module ``name`` (its file ``path``) imports anywhere in its code."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            anchor = package[: len(package) - node.level + 1] if node.level else []
            base = ".".join([*anchor, *([node.module] if node.module else [])])
            found |= {base, *(f"{base}.{alias.name}" for alias in node.names)}
    return (found & set(known)) - {name}


def mutual_imports(packages: Mapping[str, Path]) -> list[tuple[str, str]]:
    """Every pair of modules of ``packages`` that import each other, sorted."""
    modules = module_files(packages)
    imports = {name: imported_modules(name, path, modules) for name, path in modules.items()}
    return sorted({(min(a, b), max(a, b)) for a, targets in imports.items() for b in targets if a in imports[b]})


def _package(root: Path, files: Mapping[str, str]) -> dict[str, Path]:
    """A package ``pkg`` of the given sources (relative path → text) under ``root``, as ``packages``."""
    for relative, text in files.items():
        (root / "pkg" / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / "pkg" / relative).write_text(text)
    return {"pkg": root / "pkg"}


def test_the_checker_finds_each_kind_of_circle(tmp_path):
    # the controls: a lazy import, a type-only one, and a submodule that imports its own package
    packages = _package(tmp_path, {
        "__init__.py": "from .c import h\n",
        "a.py": "def f():\n    from .b import g\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\ndef g(): ...\n",
        "c.py": "from . import d\ndef h(): ...\n",
        "d.py": "import pkg.a\n",
    })
    assert mutual_imports(packages) == [("pkg", "pkg.c"), ("pkg.a", "pkg.b")]


def test_the_checker_passes_imports_that_go_one_way(tmp_path):
    packages = _package(tmp_path, {
        "__init__.py": "from .a import f\n",
        "a.py": "from .b import g\nimport pkg.sub.c as c\ndef f(): ...\n",
        "b.py": "def g(): ...\n",
        "sub/__init__.py": "",
        "sub/c.py": "from ..b import g\n",
    })
    assert mutual_imports(packages) == []
    modules = module_files(packages)
    assert imported_modules("pkg.a", modules["pkg.a"], modules) == {"pkg.b", "pkg.sub.c"}
    assert imported_modules("pkg.sub.c", modules["pkg.sub.c"], modules) == {"pkg.b"}  # `..` resolved


def test_both_packages_are_read():
    modules = module_files(PACKAGES)
    cli = "evidential_fusion_backbones.elfnet.cli"
    assert "evidential_fusion.engine.predict" in modules
    assert "evidential_fusion.tool" in imported_modules(cli, modules[cli], modules)


def test_no_two_modules_import_each_other():
    assert mutual_imports(PACKAGES) == []
