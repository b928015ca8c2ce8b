"""The report of an evaluation: :class:`EvaluationResult` (what :func:`~.evaluate.evaluate` measured),
its JSON layout, its Markdown tables and its writer, apart from the evaluator that fills it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from .evaluate_plots import write_plots
from .evaluation_layout import UNCERTAINTIES
from .output_files import write_files_atomically
from .predict import Log


def _nan_to_none(value: Any) -> Any:
    """JSON-safe copy: NaN/inf → None, tensors/arrays → lists, numpy scalars → Python numbers."""
    if isinstance(value, Mapping):
        return {str(k): _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, Tensor | np.ndarray):
        return _nan_to_none(np.asarray(value.tolist() if isinstance(value, Tensor) else value).tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass(frozen=True)
class Column:
    """One table column: a summary key, its header, a factor (100 for %) and a format."""

    key: str
    header: str
    factor: float = 1.0
    fmt: str = "{:.3f}"


TABLE_COLUMNS = (
    Column("epe", "EPE (px)"),
    Column("bad_1", "D1-1px (%)", 100, "{:.2f}"),
    Column("d1", "D1-3px (%)", 100, "{:.2f}"),
    Column("bad_3", "3px Err (%)", 100, "{:.2f}"),
    Column("occ_iou", "Occ IoU"),
    Column("aleatoric/ause", "AUSE al."),
    Column("epistemic/ause", "AUSE ep."),
    Column("aleatoric/aurg", "AURG al."),
    Column("epistemic/aurg", "AURG ep."),
    Column("aleatoric/pearson", "Pearson al."),
    Column("epistemic/pearson", "Pearson ep."),
    Column("nll", "NLL"),
    Column("coverage_0.9", "Cov. 90 (%)", 100, "{:.1f}"),
    Column("coverage_error", "Cov. err (pts)", 100, "{:.1f}"),
    Column("width_0.9", "Width 90 (px)", 1, "{:.2f}"),
)
PER_IMAGE_COLUMNS = tuple(c for c in TABLE_COLUMNS if c.key not in ("coverage_0.9", "width_0.9"))
CALIBRATION_COLUMNS = (
    Column("nll", "NLL"),
    Column("coverage_error", "Cov. err (pts)", 100, "{:.1f}"),
    Column("coverage_0.5", "Cov. 50 (%)", 100, "{:.1f}"),
    Column("coverage_0.9", "Cov. 90 (%)", 100, "{:.1f}"),
    Column("coverage_0.95", "Cov. 95 (%)", 100, "{:.1f}"),
    Column("width_0.9", "Width 90 (px)", 1, "{:.2f}"),
)


def _cell(value: Any, column: Column) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return column.fmt.format(float(value) * column.factor)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table (columns padded for reading in a terminal)."""
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) if rows else len(str(h)) for i, h in enumerate(headers)]
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths)) + " |"
    separator = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(headers), separator, *(line(r) for r in rows)])


@dataclass
class EvaluationResult:
    """Everything :func:`evaluate` measured; :meth:`to_dict` is the JSON layout."""

    dataset: str
    config: dict[str, Any]
    outputs: list[str]
    labels: dict[str, str]
    summary: dict[str, dict[str, Any]]
    correlations: dict[str, dict[str, Any]] = field(default_factory=dict)
    per_image: list[dict[str, Any]] = field(default_factory=list)

    @property
    def num_images(self) -> int:
        return len(self.per_image)

    def metric(self, output: str, key: str, reduction: str = "pooled") -> float:
        """One summary value, e.g. ``metric("fused", "epe")`` (NaN when not measured)."""
        value = self.summary[output][reduction].get(key, math.nan)
        return math.nan if value is None else float(value)

    def to_dict(self) -> dict[str, Any]:
        return _nan_to_none({
            "dataset": self.dataset,
            "num_images": self.num_images,
            "config": self.config,
            "outputs": {name: {"label": self.labels[name], **self.summary[name]} for name in self.outputs},
            "correlations": self.correlations,
            "per_image": self.per_image,
        })

    def table(self, columns: Sequence[Column] = TABLE_COLUMNS, reduction: str = "pooled") -> str:
        """Markdown table: one row per output, ``reduction`` ``"pooled"`` or ``"per_image_mean"``."""
        rows = [[self.labels[name], *(_cell(self.summary[name][reduction].get(c.key), c) for c in columns)]
                for name in self.outputs]
        return markdown_table(["output", *(c.header for c in columns)], rows)

    def per_image_table(self, columns: Sequence[Column] = PER_IMAGE_COLUMNS) -> str:
        rows = [[entry["image"], self.labels[name], *(_cell(record.get(c.key), c) for c in columns)]
                for entry in self.per_image for name, record in entry["outputs"].items()]
        return markdown_table(["image", "output", *(c.header for c in columns)], rows)

    def to_markdown(self) -> str:
        cfg = self.config
        scope = f"0 < d < {cfg['max_disparity']:g}" if cfg.get("max_disparity") else "d > 0"
        if cfg.get("exclude_occluded"):
            scope += ", not occluded"
        parts = [
            f"# Evaluation on {self.dataset}",
            "",
            f"{self.num_images} image(s); scored pixels: valid ground truth with {scope}. D1-1px = error > 1 px, "
            "D1-3px = KITTI D1 (error > 3 px and > 5 %), 3px Err = error > 3 px. AUSE/AURG in px "
            f"({cfg['num_bins']} removal fractions); Pearson = correlation of the uncertainty with the error; "
            "NLL and coverage of the Student-t predictive.",
            "",
            "## Pooled over all pixels",
            "",
            self.table(reduction="pooled"),
            "",
            "## Mean over images",
            "",
            self.table(reduction="per_image_mean"),
        ]
        image_level = [(self.labels[n], self.summary[n]["image_level"]) for n in self.outputs
                       if self.summary[n]["image_level"]]
        if image_level and self.num_images >= 2:
            rows = [[label, *(_cell(values.get(f"{k}/pearson"), Column(k, k)) for k in UNCERTAINTIES)]
                    for label, values in image_level]
            parts += ["", "## Image-level Pearson correlation (mean uncertainty vs EPE across images)", "",
                      markdown_table(["output", *UNCERTAINTIES], rows)]
        calibrated = [n for n in self.outputs if any(k.startswith("raw/") for k in self.summary[n]["pooled"])]
        if calibrated:
            rows = [[self.labels[n], state, *(_cell(self.summary[n]["pooled"].get(prefix + c.key), c)
                                              for c in CALIBRATION_COLUMNS)]
                    for n in calibrated for state, prefix in (("raw", "raw/"), ("calibrated", ""))]
            parts += ["", "## Calibration of the central intervals (pooled; raw = without the model's calibration)",
                      "", markdown_table(["output", "NIG", *(c.header for c in CALIBRATION_COLUMNS)], rows)]
        parts += ["", "## Per image", "", self.per_image_table(), ""]
        return "\n".join(parts)

    def write(self, output_dir: str | os.PathLike, plots: bool = True, backend: str = "auto",
              log: Log | None = print) -> dict[str, Path]:
        """Write ``metrics.json``, ``metrics.md`` and (``plots``) the sparsification curves, the
        correlation heat maps and the reliability diagram into ``output_dir`` (created if needed);
        returns kind → path."""
        out = Path(output_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = {"json": out / "metrics.json", "markdown": out / "metrics.md"}
        write_files_atomically({
            files["json"]: (json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n").encode(),
            files["markdown"]: self.to_markdown().encode(),
        })
        if plots:
            files.update(write_plots(self, out, backend=backend, log=log))
        return files
