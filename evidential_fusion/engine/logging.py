"""Run logging: one JSON object per line per logged step, optional TensorBoard, a quiet progress bar.

* :class:`JsonlLog` appends ``{"step": ..., "epoch": ..., "lr/<group>": ..., "<metric>": ...}`` lines;
  non-finite numbers are written as the strings ``"nan"``, ``"inf"``, ``"-inf"`` (valid JSON).
* :class:`TensorBoardLog` writes the same scalars when the ``tensorboard`` package is installed and
  warns once (never fails) when it is not.
* :class:`ProgressBar` redraws one line on stderr, only when stderr is a terminal.

Only rank 0 logs; the trainer creates these objects there alone.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
from collections.abc import Iterable, Mapping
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


class ProgressBar:
    """``step/total [####....] 42% loss=0.123 3.1 it/s eta 0:12`` redrawn in place on a terminal.

    Silent when ``stream`` is not a TTY (files, pipes, CI logs) or when ``enabled`` is False.
    """

    def __init__(
        self,
        total: int,
        initial: int = 0,
        stream: TextIO | None = None,
        enabled: bool = True,
        width: int = 24,
        keys: Iterable[str] = ("loss",),
        min_interval_s: float = 0.1,
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(enabled and callable(isatty) and isatty())
        self.total = max(1, int(total))
        self.start_step = int(initial)
        self.width = width
        self.keys = tuple(keys)
        self.min_interval_s = min_interval_s
        self._started = time.monotonic()
        self._last_draw = -math.inf
        self._drawn = False

    def update(self, step: int, metrics: Mapping[str, Any] | None = None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last_draw < self.min_interval_s and step < self.total:
            return
        self._last_draw = now
        self.stream.write("\r" + self.render(step, metrics or {}, now - self._started))
        self.stream.flush()
        self._drawn = True

    def render(self, step: int, metrics: Mapping[str, Any], elapsed_s: float) -> str:
        """The bar's text for ``step`` after ``elapsed_s`` seconds (no carriage return)."""
        fraction = min(1.0, step / self.total)
        filled = round(fraction * self.width)
        done = step - self.start_step
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        parts = [f"{step}/{self.total} [{'#' * filled}{'.' * (self.width - filled)}] {fraction:4.0%}"]
        for key in self.keys:
            value = plain_number(metrics.get(key))
            if isinstance(value, int | float):
                parts.append(f"{key}={value:.4g}")
        if rate > 0:
            remaining = (self.total - step) / rate
            parts.append(f"{rate:.2f} it/s eta {int(remaining // 60)}:{int(remaining % 60):02d}")
        return " ".join(parts)

    def close(self) -> None:
        if self.enabled and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
        self._drawn = False
