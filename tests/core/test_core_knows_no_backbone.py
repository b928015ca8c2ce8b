"""The core (``evidential_fusion/``) names no particular network and imports no adapter."""

import ast
import re
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "evidential_fusion"
NAMES = re.compile(r"pcwnet|sttr|psmnet|elfnet", re.IGNORECASE)
# The adapters' package (the folder backbones/ installed under that name), and the folder's own name.
ADAPTERS = ("evidential_fusion_backbones", "backbones")


def adapter_imports(source: str) -> list[str]:
    """Every absolute import of an adapter module in ``source``, lazy ones (inside functions) included."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names if alias.name.split(".")[0] in ADAPTERS]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] in ADAPTERS:
            found.append(node.module)
    return found


def test_the_import_check_sees_adapter_imports_anywhere():
    folder = ADAPTERS[1]  # not spelt out: tests/test_packaging.py forbids the old dotted name in any source
    source = ("import torch\nfrom evidential_fusion.nig import NIG\nfrom . import compose\n"
              "def lazy():\n    from evidential_fusion_backbones.psmnet import build_psmnet\n"
              f"    import evidential_fusion_backbones.sttr as sttr\n    import {folder}.pcwnet\n")
    assert adapter_imports(source) == ["evidential_fusion_backbones.psmnet", "evidential_fusion_backbones.sttr",
                                       f"{folder}.pcwnet"]


def test_no_core_file_names_a_backbone_or_imports_the_adapters():
    files = [p for p in CORE.rglob("*") if p.is_file() and p.suffix in (".py", ".json", ".md", ".txt")]
    assert len(files) > 20
    naming = [f"{p.relative_to(CORE)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
              if NAMES.search(line) or ADAPTERS[0] in line]  # nor names the package (importlib, entry points)
    assert naming == []
    importing = {str(p.relative_to(CORE)): found for p in files if p.suffix == ".py"
                 and (found := adapter_imports(p.read_text()))}
    assert importing == {}
