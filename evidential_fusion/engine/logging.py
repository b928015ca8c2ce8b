"""Run logging: one JSON object per line per logged step and optional TensorBoard.

* :class:`JsonlLog` appends ``{"step": ..., "epoch": ..., "lr/<group>": ..., "<metric>": ...}`` lines;
  non-finite numbers are written as the strings ``"nan"``, ``"inf"``, ``"-inf"`` (valid JSON).
* :class:`TensorBoardLog` writes the same scalars when the ``tensorboard`` package is installed and
  warns once (never fails) when it is not.

What a person watching sees (a bar or plain lines) is :mod:`evidential_fusion.engine.progress`.

Only rank 0 logs; the trainer creates these objects there alone.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

from torch import Tensor


def plain_number(value: Any) -> Any:
    """A JSON-ready value: 0-dim tensors and numbers become float/int, non-finite floats strings."""
    if isinstance(value, Tensor):
        value = value.detach().item() if value.numel() == 1 else value.detach().tolist()
    if isinstance(value, bool):
        return value
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


class JsonlLog:
    """Append-only JSON-lines log, flushed after every record."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: TextIO | None = self.path.open("a", encoding="utf-8")

    def write(self, record: Mapping[str, Any]) -> None:
        if self._stream is None:
            raise RuntimeError(f"log {self.path} is closed")
        self._stream.write(json.dumps({k: plain_number(v) for k, v in record.items()}) + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All records of a JSON-lines file (a torn last line, from a crash mid-write, is skipped)."""
    records = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def truncate_jsonl(path: str | os.PathLike, last_step: int) -> None:
    """Keep only records with ``step <= last_step`` (used on resume, so that steps a crashed run logged
    after its last checkpoint are not logged twice). Rewrites the file atomically."""
    path = Path(path)
    if not path.is_file():
        return
    kept = [r for r in read_jsonl(path) if int(r.get("step", 0)) <= last_step]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
    os.replace(tmp, path)


class TensorBoardLog:
    """Scalars to TensorBoard event files, if ``tensorboard`` is installed (else a one-time warning)."""

    def __init__(self, log_dir: str | os.PathLike) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            warnings.warn(
                "TensorBoard logging was asked for but the 'tensorboard' package is not installed "
                "(pip install tensorboard); logging to JSONL only",
                stacklevel=2,
            )
            self._writer = None
        else:
            self._writer = SummaryWriter(log_dir=str(log_dir))

    @property
    def active(self) -> bool:
        return self._writer is not None

    def write(self, step: int, record: Mapping[str, Any]) -> None:
        if self._writer is None:
            return
        for key, value in record.items():
            value = plain_number(value)
            if isinstance(value, int | float) and not isinstance(value, bool) and key != "step":
                self._writer.add_scalar(key, value, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
