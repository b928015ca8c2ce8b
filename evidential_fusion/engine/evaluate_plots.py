"""Plots of an :class:`~.evaluation_report.EvaluationResult`: sparsification curves, the correlation heat map of
(EPE, aleatoric, epistemic) like Figure 3c/d of Lou et al. 2023, and the reliability diagram of the
central predictive intervals (nominal vs observed coverage, before and after calibration).

With matplotlib installed (extra ``plots``) the figures are matplotlib's (the sparsification one via
:func:`evidential_fusion.viz.plot_sparsification`); without it, ``backend="auto"`` says so once and draws
the same plots as PNG with OpenCV, so an evaluation always produces its pictures. Every file is
written atomically.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from evidential_fusion.data.optional import MissingOptionalDependencyError, import_optional

from .evaluation_layout import CORRELATION_VARIABLES, UNCERTAINTIES
from .output_files import encode_png, write_files_atomically
from .predict import Log

PLOT_BACKENDS = ("auto", "matplotlib", "opencv")

_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def _plot_backend(backend: str, log: Log | None) -> str:
    if backend not in PLOT_BACKENDS:
        raise ValueError(f"plot backend must be one of {PLOT_BACKENDS}, got {backend!r}")
    if backend == "opencv":
        return backend
    try:
        import_optional("matplotlib.figure", extra="plots", feature="matplotlib plots")
    except MissingOptionalDependencyError:
        if backend == "matplotlib":
            raise
        if log is not None:
            log("matplotlib is not installed, so the plots are drawn with OpenCV "
                "(pip install 'evidential-fusion[plots]' for matplotlib figures)")
        return "opencv"
    return "matplotlib"


class PlottedResult(Protocol):
    """What :func:`write_plots` reads of an :class:`~.evaluation_report.EvaluationResult`, which writes
    its plots with it (so this module names no report type and imports nothing of the evaluator)."""

    dataset: str
    outputs: list[str]
    labels: dict[str, str]
    summary: dict[str, dict[str, Any]]
    correlations: dict[str, dict[str, Any]]


def write_plots(result: PlottedResult, output_dir: str | os.PathLike, backend: str = "auto",
                log: Log | None = print) -> dict[str, Path]:
    """Sparsification curves (one PNG per uncertainty, every output with its oracle) and one
    correlation heat map per output with uncertainty; returns kind → path."""
    chosen = _plot_backend(backend, log)
    out = Path(output_dir)
    files: dict[str, Path] = {}
    for kind in UNCERTAINTIES:
        series = {result.labels[n]: result.summary[n]["sparsification"][kind] for n in result.outputs
                  if kind in result.summary[n]["sparsification"]}
        if series:
            path = out / f"sparsification_{kind}.png"
            plot_sparsification_curves(series, path, title=f"Sparsification ({kind} uncertainty)", backend=chosen)
            files[f"sparsification_{kind}"] = path
    for name, correlations in result.correlations.items():
        path = out / f"correlation_{name}.png"
        plot_correlation_heatmap(correlations, path, title=result.labels[name], backend=chosen)
        files[f"correlation_{name}"] = path
    reliability = {result.labels[n]: result.summary[n]["reliability"] for n in result.outputs
                   if result.summary[n].get("reliability")}
    if reliability:
        path = out / "reliability.png"
        plot_reliability_diagram(reliability, path, title=f"Reliability of the central intervals ({result.dataset})",
                                 backend=chosen)
        files["reliability"] = path
    return files


def reliability_lines(series: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, list[float], list[float], bool]]:
    """(label, nominal levels, observed coverages, raw?) per curve: the calibrated one of every output
    and, when present, its uncalibrated one (``coverage_raw``); levels and coverages are fractions."""
    lines = []
    for name, s in series.items():
        levels = [float(level) for level in s["levels"]]
        has_raw = s.get("coverage_raw") is not None
        if has_raw:
            lines.append((f"{name} (raw)", levels, [_finite(v) for v in s["coverage_raw"]], True))
        lines.append((f"{name} (calibrated)" if has_raw else name, levels, [_finite(v) for v in s["coverage"]],
                      False))
    return lines


def _finite(value: Any) -> float:
    return math.nan if value is None else float(value)


def plot_reliability_diagram(series: Mapping[str, Mapping[str, Any]], path: str | os.PathLike,
                             title: str = "Reliability of the central intervals", backend: str = "auto") -> Path:
    """Reliability diagram: nominal probability of the central predictive interval (x) against the
    observed fraction of pixels inside it (y), one colour per output; solid after calibration (or the
    only curve), dashed before; the grey diagonal is perfect calibration. ``series``: output name →
    ``{"levels", "coverage", "coverage_raw" (optional)}`` (the ``reliability`` entry of a summary)."""
    path = Path(path)
    colours = {name: _PALETTE[i % len(_PALETTE)] for i, name in enumerate(series)}
    lines = reliability_lines(series)
    owner = [name for name, s in series.items() for _ in range(2 if s.get("coverage_raw") is not None else 1)]
    xlabel, ylabel = "nominal coverage of the central interval", "observed coverage"
    if _plot_backend(backend, None) == "matplotlib":
        figure_module = import_optional("matplotlib.figure", extra="plots", feature="the reliability diagram")
        figure = figure_module.Figure(figsize=(6.4, 5.2), dpi=120)
        axes = figure.add_subplot(1, 1, 1)
        axes.plot([0, 1], [0, 1], color="0.6", linewidth=1, label="ideal")
        for (label, xs, ys, raw), name in zip(lines, owner):
            colour = tuple(c / 255 for c in colours[name])
            axes.plot(xs, ys, "--" if raw else "-", marker="o", markersize=3, color=colour, label=label)
        axes.set(xlim=(0, 1), ylim=(0, 1), xlabel=xlabel, ylabel=ylabel)
        axes.set_aspect("equal")
        axes.grid(alpha=0.3)
        axes.legend(fontsize=7, loc="upper left")
        axes.set_title(title, fontsize=9)
        figure.tight_layout()
        _save_figure(figure, path)
        return path
    drawn = [("ideal", [0.0, 1.0], [0.0, 1.0], (150, 150, 150), True)]
    drawn += [(label, xs, ys, colours[name], raw) for (label, xs, ys, raw), name in zip(lines, owner)]
    write_files_atomically({path: encode_png(draw_line_plot(drawn, title, xlabel, ylabel))})
    return path


def plot_sparsification_curves(series: Mapping[str, Mapping[str, Any]], path: str | os.PathLike,
                               title: str = "Sparsification", backend: str = "auto") -> Path:
    """Plot name → ``{"fractions", "curve", "oracle"}`` (solid: by uncertainty, dashed: oracle) to ``path``."""
    path = Path(path)
    chosen = _plot_backend(backend, None)
    if chosen == "matplotlib":
        from evidential_fusion.viz import plot_sparsification

        figure = plot_sparsification(
            {name: {"fractions": s["fractions"], "curve_pooled": s["curve"], "oracle_pooled": s["oracle"]}
             for name, s in series.items() if s.get("curve") is not None}, title=title)
        _save_figure(figure, path)
        return path
    lines = []
    for index, (name, s) in enumerate(series.items()):
        if s.get("curve") is None:
            continue
        colour = _PALETTE[index % len(_PALETTE)]
        lines.append((name, s["fractions"], s["curve"], colour, False))
        if s.get("oracle") is not None:
            lines.append((f"{name} (oracle)", s["fractions"], s["oracle"], colour, True))
    picture = draw_line_plot(lines, title, "fraction of pixels removed", "mean error of kept pixels (px)")
    write_files_atomically({path: encode_png(picture)})
    return path


def plot_correlation_heatmap(correlations: Mapping[str, Any], path: str | os.PathLike, title: str = "",
                             level: str = "auto", backend: str = "auto") -> Path:
    """Heat map of the 3×3 Pearson matrix of (EPE, aleatoric, epistemic), like the paper's Fig. 3c/d.

    ``level``: ``"image"`` (across images, the paper's analysis), ``"pixel"``, or ``"auto"`` (image
    level when at least 3 images were scored, else pixel level).
    """
    path = Path(path)
    if level == "auto":
        level = "image" if correlations.get("num_images", 0) >= 3 else "pixel"
    if level not in ("image", "pixel"):
        raise ValueError(f"level must be 'image', 'pixel' or 'auto', got {level!r}")
    matrix = np.array([[math.nan if v is None else v for v in row] for row in correlations[level]], dtype=float)
    names = list(correlations.get("variables", CORRELATION_VARIABLES))
    heading = f"{title} - Pearson correlation ({level} level)".strip(" -")
    if _plot_backend(backend, None) == "matplotlib":
        _save_figure(_matplotlib_heatmap(matrix, names, heading), path)
    else:
        write_files_atomically({path: encode_png(draw_heatmap(matrix, names, heading))})
    return path


def _save_figure(figure: Any, path: Path) -> None:
    temporary = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        figure.savefig(str(temporary))
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def _matplotlib_heatmap(matrix: np.ndarray, names: Sequence[str], title: str) -> Any:
    figure_module = import_optional("matplotlib.figure", extra="plots", feature="the correlation heat map")
    figure = figure_module.Figure(figsize=(4.6, 3.8), dpi=120)
    axes = figure.add_subplot(1, 1, 1)
    image = axes.imshow(np.nan_to_num(matrix, nan=0.0), cmap="coolwarm", vmin=-1.0, vmax=1.0)
    axes.set_xticks(range(len(names)), labels=names)
    axes.set_yticks(range(len(names)), labels=names)
    for i in range(len(names)):
        for j in range(len(names)):
            text = "n/a" if not np.isfinite(matrix[i, j]) else f"{matrix[i, j]:.2f}"
            axes.text(j, i, text, ha="center", va="center", fontsize=10)
    axes.set_title(title, fontsize=9)
    figure.colorbar(image, ax=axes)
    figure.tight_layout()
    return figure


def _put_text(canvas: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.45,
              colour: tuple[int, int, int] = (0, 0, 0), centre: bool = False) -> None:
    font = cv2.FONT_HERSHEY_SIMPLEX
    (width, height), _ = cv2.getTextSize(text, font, scale, 1)
    x, y = origin
    if centre:
        x, y = x - width // 2, y + height // 2
    cv2.putText(canvas, text, (int(x), int(y)), font, scale, colour, 1, cv2.LINE_AA)


def _dashed_line(canvas: np.ndarray, start: tuple[int, int], end: tuple[int, int], colour: tuple[int, int, int],
                 dash: int = 6) -> None:
    length = math.hypot(end[0] - start[0], end[1] - start[1])
    pieces = max(1, int(length // dash))
    for k in range(0, pieces, 2):
        a = (start[0] + (end[0] - start[0]) * k / pieces, start[1] + (end[1] - start[1]) * k / pieces)
        t = min(1.0, (k + 1) / pieces)
        b = (start[0] + (end[0] - start[0]) * t, start[1] + (end[1] - start[1]) * t)
        cv2.line(canvas, (round(a[0]), round(a[1])), (round(b[0]), round(b[1])), colour, 1, cv2.LINE_AA)


def draw_line_plot(lines: Sequence[tuple[str, Sequence[float], Sequence[float], tuple[int, int, int], bool]],
                   title: str, xlabel: str, ylabel: str, x_range: tuple[float, float] = (0.0, 1.0),
                   size: tuple[int, int] = (440, 840)) -> np.ndarray:
    """A line chart as an (H, W, 3) uint8 RGB picture drawn with OpenCV: ``lines`` are
    (label, xs, ys, RGB colour, dashed); the y axis runs from 0 to the largest value, the legend sits
    right of the axes."""
    height, width = size
    canvas = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, width - 230, 40, height - 55
    finite = [float(y) for _, _, ys, _, _ in lines for y in ys if math.isfinite(float(y))]
    y_max = max(finite) * 1.05 if finite and max(finite) > 0 else 1.0
    x_low, x_high = x_range

    def to_pixel(x: float, y: float) -> tuple[int, int]:
        return (round(left + (right - left) * (x - x_low) / (x_high - x_low)),
                round(bottom - (bottom - top) * y / y_max))

    cv2.rectangle(canvas, (left, top), (right, bottom), (0, 0, 0), 1)
    for k in range(6):
        x_value, y_value = x_low + (x_high - x_low) * k / 5, y_max * k / 5
        px, _ = to_pixel(x_value, 0)
        _, py = to_pixel(x_low, y_value)
        cv2.line(canvas, (px, bottom), (px, bottom + 4), (0, 0, 0), 1)
        cv2.line(canvas, (left - 4, py), (left, py), (0, 0, 0), 1)
        _put_text(canvas, f"{x_value:.1f}", (px, bottom + 16), 0.38, centre=True)
        _put_text(canvas, f"{y_value:.3g}", (8, py + 4), 0.38)
    for _, xs, ys, colour, dashed in lines:
        points = [to_pixel(float(x), float(y)) for x, y in zip(xs, ys) if math.isfinite(float(y))]
        for a, b in itertools.pairwise(points):
            if dashed:
                _dashed_line(canvas, a, b, colour)
            else:
                cv2.line(canvas, a, b, colour, 2, cv2.LINE_AA)
    for index, (label, _, _, colour, dashed) in enumerate(lines):
        y = top + 8 + 18 * index
        if dashed:
            _dashed_line(canvas, (right + 12, y), (right + 40, y), colour)
        else:
            cv2.line(canvas, (right + 12, y), (right + 40, y), colour, 2, cv2.LINE_AA)
        _put_text(canvas, label, (right + 46, y + 4), 0.4)
    _put_text(canvas, title, ((left + right) // 2, 18), 0.5, centre=True)
    _put_text(canvas, xlabel, ((left + right) // 2, height - 18), 0.42, centre=True)
    _put_text(canvas, ylabel, (8, top - 10), 0.38)
    return canvas


def _diverging(value: float) -> tuple[int, int, int]:
    """Blue (−1) → white (0) → red (+1), RGB; grey for NaN."""
    if not math.isfinite(value):
        return (200, 200, 200)
    t = max(-1.0, min(1.0, value))
    low, high = np.array((59, 76, 192)), np.array((180, 4, 38))
    white = np.array((245, 245, 245))
    colour = white + (high - white) * t if t >= 0 else white + (low - white) * (-t)
    return tuple(round(float(c)) for c in colour)


def draw_heatmap(matrix: np.ndarray, names: Sequence[str], title: str, cell: int = 100) -> np.ndarray:
    """An annotated correlation heat map as (H, W, 3) uint8 RGB, drawn with OpenCV."""
    count = len(names)
    left, top = 90, 40
    canvas = np.full((top + count * cell + 40, left + count * cell + 20, 3), 255, np.uint8)
    for i in range(count):
        for j in range(count):
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(canvas, (x0, y0), (x0 + cell - 2, y0 + cell - 2), _diverging(matrix[i, j]), -1)
            text = "n/a" if not math.isfinite(matrix[i, j]) else f"{matrix[i, j]:.2f}"
            _put_text(canvas, text, (x0 + cell // 2, y0 + cell // 2), 0.6, centre=True)
        _put_text(canvas, names[i], (6, top + i * cell + cell // 2 + 4), 0.42)
        _put_text(canvas, names[i], (left + i * cell + cell // 2, top + count * cell + 16), 0.42, centre=True)
    _put_text(canvas, title, (canvas.shape[1] // 2, 18), 0.45, centre=True)
    return canvas
