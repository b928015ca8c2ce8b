"""The core (``evidential_fusion/``) names no particular network and imports no adapter."""

import re
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "evidential_fusion"
NAMES = re.compile(r"pcwnet|sttr|psmnet|elfnet", re.IGNORECASE)


def test_no_core_file_names_a_backbone_or_imports_the_adapters():
    files = [p for p in CORE.rglob("*") if p.is_file() and p.suffix in (".py", ".json", ".md", ".txt")]
    assert len(files) > 20
    naming = [f"{p.relative_to(CORE)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
              if NAMES.search(line)]
    assert naming == []
    importing = [str(p.relative_to(CORE)) for p in files if p.suffix == ".py"
                 and re.search(r"^\s*(from|import)\s+backbones\b", p.read_text(), re.MULTILINE)]
    assert importing == []
