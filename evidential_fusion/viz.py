"""Pictures: colour-mapped disparity / error / uncertainty maps, side-by-side panels, sparsification plots.

Every picture is a uint8 RGB array (H, W, 3); :func:`save_png` writes one. Maps may be NumPy arrays
or tensors of shape (H, W) (a leading batch/channel dimension of size 1 is dropped). Pixels outside
``valid`` (or non-finite) are painted ``invalid_color``. Colour maps are OpenCV's
(``cv2.applyColorMap``); :func:`plot_sparsification` needs matplotlib (extra ``plots``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.data.optional import import_optional

COLORMAPS = {
    "magma": cv2.COLORMAP_MAGMA,
    "inferno": cv2.COLORMAP_INFERNO,
    "plasma": cv2.COLORMAP_PLASMA,
    "viridis": cv2.COLORMAP_VIRIDIS,
    "turbo": cv2.COLORMAP_TURBO,
    "jet": cv2.COLORMAP_JET,
    "hot": cv2.COLORMAP_HOT,
    "bone": cv2.COLORMAP_BONE,
}
Colour = tuple[int, int, int]


def _as_map(values: Any, name: str) -> np.ndarray:
    array = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    while array.ndim > 2 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) map, got shape {array.shape}")
    return array


def colorize(values: Any, vmin: float | None = None, vmax: float | None = None, colormap: str = "magma",
             valid: Any = None, invalid_color: Colour = (0, 0, 0)) -> np.ndarray:
    """Map (H, W) values linearly from [vmin, vmax] onto an OpenCV colour map.

    ``vmin``/``vmax`` default to the min/max of the valid values; values outside are clipped.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    if colormap not in COLORMAPS:
        raise ValueError(f"unknown colormap {colormap!r}; choose from {sorted(COLORMAPS)}")
    array = _as_map(values, "values").astype(np.float64)
    keep = np.isfinite(array)
    if valid is not None:
        mask = _as_map(valid, "valid").astype(bool)
        if mask.shape != array.shape:
            raise ValueError(f"valid {mask.shape} and values {array.shape} differ in shape")
        keep &= mask
    chosen = array[keep]
    low = float(chosen.min()) if vmin is None and chosen.size else (0.0 if vmin is None else float(vmin))
    high = float(chosen.max()) if vmax is None and chosen.size else (1.0 if vmax is None else float(vmax))
    span = high - low if high > low else 1.0
    scaled = np.clip((np.where(keep, array, low) - low) / span, 0.0, 1.0)
    codes = np.rint(scaled * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(codes, COLORMAPS[colormap]), cv2.COLOR_BGR2RGB)
    rgb[~keep] = np.asarray(invalid_color, dtype=np.uint8)
    return rgb


def colorize_disparity(disparity: Any, valid: Any = None, max_disparity: float | None = None,
                       colormap: str = "magma") -> np.ndarray:
    """Disparity from 0 (dark) to ``max_disparity`` (bright; default: the largest valid value)."""
    return colorize(disparity, vmin=0.0, vmax=max_disparity, colormap=colormap, valid=valid)


def colorize_error(error: Any, valid: Any = None, max_error: float = 5.0, colormap: str = "jet") -> np.ndarray:
    """Absolute error from 0 px (blue) to ``max_error`` px and above (red)."""
    return colorize(error, vmin=0.0, vmax=max_error, colormap=colormap, valid=valid)


def colorize_uncertainty(uncertainty: Any, valid: Any = None, vmax: float | None = None, percentile: float = 99.0,
                         log: bool = False, colormap: str = "inferno") -> np.ndarray:
    """Uncertainty from 0 to ``vmax`` (default: the ``percentile``-th percentile of the valid values,
    so a few huge values do not wash the picture out); ``log`` maps ``log1p`` of the values instead."""
    array = _as_map(uncertainty, "uncertainty").astype(np.float64)
    if log:
        array = np.log1p(np.maximum(array, 0.0))
        vmax = None if vmax is None else float(np.log1p(vmax))
    if vmax is None:
        keep = np.isfinite(array) if valid is None else np.isfinite(array) & _as_map(valid, "valid").astype(bool)
        vmax = float(np.percentile(array[keep], percentile)) if keep.any() else 1.0
    return colorize(array, vmin=0.0, vmax=vmax, colormap=colormap, valid=valid)


def to_rgb_uint8(image: Any) -> np.ndarray:
    """An image for a panel: (H, W) grey or (H, W, 3) RGB, uint8 or float in [0, 255]; (3, H, W)
    tensors are transposed."""
    array = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.ndim == 3 and array.shape[0] == 3 and array.shape[2] != 3:
        array = array.transpose(1, 2, 0)
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"panel images must be (H, W) or (H, W, 3), got {array.shape}")
    if array.dtype != np.uint8:
        array = np.rint(np.clip(array, 0, 255)).astype(np.uint8)
    return array


def make_panel(images: Sequence[Any], titles: Sequence[str] | None = None, columns: int | None = None,
               title_height: int = 28, gap: int = 6, background: Colour = (255, 255, 255),
               text_color: Colour = (0, 0, 0)) -> np.ndarray:
    """Tile images in a grid (row by row) with a title above each.

    All tiles are resized to the first image's size. ``columns`` defaults to all in one row.

    Returns:
        uint8 RGB.
    """
    if not images:
        raise ValueError("make_panel needs at least one image")
    if titles is not None and len(titles) != len(images):
        raise ValueError(f"{len(titles)} titles for {len(images)} images")
    tiles = [to_rgb_uint8(image) for image in images]
    height, width = tiles[0].shape[:2]
    tiles = [t if t.shape[:2] == (height, width) else cv2.resize(t, (width, height), interpolation=cv2.INTER_AREA)
             for t in tiles]
    columns = len(tiles) if columns is None else max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    header = title_height if titles is not None else 0
    cell_h, cell_w = height + header, width
    canvas = np.empty((rows * cell_h + (rows + 1) * gap, columns * cell_w + (columns + 1) * gap, 3), np.uint8)
    canvas[:] = np.asarray(background, dtype=np.uint8)
    for index, tile in enumerate(tiles):
        row, col = divmod(index, columns)
        top = gap + row * (cell_h + gap)
        left = gap + col * (cell_w + gap)
        canvas[top + header:top + header + height, left:left + width] = tile
        if titles is not None:
            _draw_title(canvas, str(titles[index]), left, top, width, header, text_color)
    return canvas


def _draw_title(canvas: np.ndarray, text: str, left: int, top: int, width: int, header: int, colour: Colour) -> None:
    """Write ``text`` inside the header box (top, left, header × width), shrunk until it fits."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = cv2.getFontScaleFromHeight(font, max(1, int(header * 0.55)), 1)
    while True:
        (text_w, text_h), baseline = cv2.getTextSize(text, font, scale, 1)
        if (text_w <= width - 4 and text_h + baseline + 2 <= header) or scale < 0.2:
            break
        scale *= 0.85
    # draw on a copy of the header box so that nothing can spill onto the tiles
    box = canvas[top:top + header, left:left + width].copy()
    cv2.putText(box, text, (2, header - baseline - 1), font, scale, tuple(int(c) for c in colour), 1, cv2.LINE_AA)
    canvas[top:top + header, left:left + width] = box


def error_comparison_panel(left: Any, predictions: Mapping[str, Any], target: Any, valid: Any = None,
                           max_error: float = 5.0, columns: int | None = None) -> np.ndarray:
    """The paper's side-by-side error figure: the left image, then one error map per method
    (name → predicted disparity), all on the same 0–``max_error`` px scale."""
    target_map = _as_map(target, "target")
    images = [to_rgb_uint8(left)]
    titles = ["Left image"]
    for name, prediction in predictions.items():
        images.append(colorize_error(np.abs(_as_map(prediction, name) - target_map), valid, max_error))
        titles.append(str(name))
    return make_panel(images, titles, columns=columns)


def uncertainty_panel(
    left: Any, prediction: Any, target: Any | None = None, valid: Any = None,
    aleatoric: Any | None = None, epistemic: Any | None = None,
    max_disparity: float | None = None, max_error: float = 5.0, columns: int | None = 3,
) -> np.ndarray:
    """Side-by-side maps of one prediction with titles: left image, prediction, ground truth, error,
    aleatoric and epistemic uncertainty (those given), sharing one disparity range."""
    prediction_map = _as_map(prediction, "prediction")
    if max_disparity is None:
        reference = prediction_map if target is None else _as_map(target, "target")
        finite = reference[np.isfinite(reference)]
        max_disparity = float(finite.max()) if finite.size else 1.0
    images: list[np.ndarray] = [to_rgb_uint8(left), colorize_disparity(prediction_map, max_disparity=max_disparity)]
    titles = ["Left image", "Prediction"]
    if target is not None:
        target_map = _as_map(target, "target")
        images += [colorize_disparity(target_map, valid, max_disparity),
                   colorize_error(np.abs(prediction_map - target_map), valid, max_error)]
        titles += ["Ground truth", f"Error (0-{max_error:g} px)"]
    for name, value in (("Aleatoric", aleatoric), ("Epistemic", epistemic)):
        if value is not None:
            images.append(colorize_uncertainty(value))
            titles.append(f"{name} uncertainty")
    return make_panel(images, titles, columns=columns)


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a uint8 RGB (or grey) picture as PNG; returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"save_png writes .png files, got {path.name}")
    write_rgb(path, to_rgb_uint8(image))
    return path


def _curve_parts(result: Any) -> tuple[Sequence[float], Sequence[float], Sequence[float] | None]:
    """(fractions, curve, oracle) from a :class:`~.metrics.uncertainty.Sparsification` or the dict of
    ``SparsificationMetrics.compute()``."""
    if isinstance(result, Mapping):
        curve = result.get("curve_pooled", result.get("curve_per_image"))
        oracle = result.get("oracle_pooled", result.get("oracle_per_image"))
        if curve is None:
            raise ValueError("the metrics dict holds no curve (no image was scored)")
        return result["fractions"], curve, oracle
    return result.fractions.tolist(), result.curve.tolist(), result.oracle.tolist()


def plot_sparsification(results: Mapping[str, Any], path: str | Path | None = None,
                        title: str = "Sparsification", ylabel: str = "mean error of kept pixels (px)"):
    """Plot sparsification curves (solid) with their oracles (dashed) against the removed fraction.

    Args:
        results: name → :class:`~.metrics.uncertainty.Sparsification` or the dict returned by
            :meth:`~.metrics.uncertainty.SparsificationMetrics.compute`.
        path: if given, the figure is saved there (format from the extension).

    Returns:
        The ``matplotlib.figure.Figure`` (made without pyplot, so no GUI backend is touched).

    Raises:
        MissingOptionalDependencyError: matplotlib is not installed (``pip install evidential-fusion[plots]``).
    """
    figure_module = import_optional("matplotlib.figure", extra="plots", feature="plot_sparsification")
    figure = figure_module.Figure(figsize=(5.0, 3.6), dpi=120)
    axes = figure.add_subplot(1, 1, 1)
    for index, (name, result) in enumerate(results.items()):
        fractions, curve, oracle = _curve_parts(result)
        colour = f"C{index % 10}"
        axes.plot(fractions, curve, color=colour, label=name)
        if oracle is not None:
            axes.plot(fractions, oracle, color=colour, linestyle="--", label=f"{name} (oracle)")
    axes.set_xlabel("fraction of pixels removed")
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.legend(fontsize="small")
    figure.tight_layout()
    if path is not None:
        figure.savefig(str(path))
    return figure
