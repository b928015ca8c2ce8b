"""The benchmark scripts' recorded results: one JSON-lines file per script under ``benchmarks/results/``,
from which ``benchmarks/report.py`` renders ``benchmarks/README.md``.

A script given ``--record NAME`` writes its JSON lines there (atomically: a reader never sees half a
file), each result with the machine it was measured on and the commit.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evidential_fusion.engine.output_files import write_files_atomically

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def results_path(name: str) -> Path:
    """``benchmarks/results/NAME.jsonl``; NAME is a plain file stem."""
    if not name or Path(name).name != name or name.startswith("."):
        raise ValueError(f"--record takes a plain name such as 'speed', not {name!r}")
    return RESULTS_DIR / f"{name}.jsonl"


def write_text_atomically(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` so that ``path`` is either the old file or the whole new one (the
    engine's all-or-nothing writer, which prediction outputs use too)."""
    return write_files_atomically({Path(path): text.encode("utf-8")})[0]


def write_records(path: str | os.PathLike, records: Sequence[dict[str, Any]]) -> Path:
    """Write ``records`` as JSON lines to ``path``, replacing it atomically."""
    return write_text_atomically(path, "".join(json.dumps(record) + "\n" for record in records))


def read_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a JSON-lines results file."""
    with open(path, encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]
