"""Pictures: colour-mapped disparity / error / uncertainty maps, side-by-side panels, sparsification plots.

Every picture is a uint8 RGB array (H, W, 3); :func:`save_png` writes one. Maps may be NumPy arrays
or tensors of shape (H, W) (a leading batch/channel dimension of size 1 is dropped). Pixels outside
``valid`` (or non-finite) are painted ``invalid_color``. Colour maps are OpenCV's
(``cv2.applyColorMap``); :func:`plot_sparsification` needs matplotlib (extra ``plots``).

A :class:`ColourScale` says how one map's values became colours (range, unit, colour map, clipping);
:func:`colorbar` draws it as a labelled bar, and :func:`uncertainty_panel` puts one under every map:
one disparity scale for prediction and ground truth, the error clipped at a stated value, the
uncertainties as standard deviations in px.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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
#: Where the panels paint pixels without ground truth: a grey that magma, inferno and jet never give.
NO_GROUND_TRUTH_COLOR: Colour = (128, 128, 128)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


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


_NICE_MANTISSAS = (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def nice_ceil(value: float) -> float:
    """The smallest "round" number (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 times a power of ten) that is
    at least ``value``, for the top of a colour scale; 1 for values that are not > 0 or not finite.

    Example:
        >>> nice_ceil(29.95), nice_ceil(0.862), nice_ceil(9.2), nice_ceil(5.0), nice_ceil(0.0)
        (30.0, 1.0, 10.0, 5.0, 1.0)
    """
    if not (math.isfinite(value) and value > 0):
        return 1.0
    power = 10.0 ** math.floor(math.log10(value))
    for mantissa in _NICE_MANTISSAS:
        candidate = float(f"{mantissa * power:.12g}")  # 1.2 * 0.1 -> 0.12, not 0.12000000000000001
        if candidate >= value * (1 - 1e-12):
            return candidate
    return float(f"{10 * power:.12g}")


def nice_ticks(vmin: float, vmax: float, max_intervals: int = 6) -> list[float]:
    """Tick values from ``vmin`` to ``vmax``: multiples of a 1/2/2.5/5 × 10^k step, at most
    ``max_intervals`` steps apart (a step that also lands on ``vmax`` preferred); both ends are always
    ticks, an end replacing a multiple closer to it than half a step.

    Example:
        >>> nice_ticks(0, 30), nice_ticks(0, 1.2, 4), nice_ticks(0, 37.3, 4)
        ([0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0], [0.0, 0.4, 0.8, 1.2], [0.0, 10.0, 20.0, 30.0, 37.3])
    """
    vmin, vmax = float(vmin), float(vmax)
    span = vmax - vmin
    if not (math.isfinite(span) and span > 0):
        return [vmin]
    max_intervals = max(1, max_intervals)
    steps = sorted(float(f"{m * 10.0 ** k:.12g}") for k in range(math.floor(math.log10(span)) - 2,
                                                                 math.floor(math.log10(span)) + 2)
                   for m in (1.0, 2.0, 2.5, 4.0, 5.0))
    fitting = [step for step in steps if span / step <= max_intervals + 1e-9]
    if not fitting:
        return [vmin, vmax]
    landing = [step for step in fitting if abs(span / step - round(span / step)) < 1e-6]
    # a step landing on vmax, unless it leaves too few ticks
    step = landing[0] if landing and span / landing[0] >= max(2, max_intervals // 2) - 1e-9 else fitting[0]
    first = math.ceil(vmin / step - 1e-9)
    ticks = [float(f"{k * step:.12g}") for k in range(first, math.floor(vmax / step + 1e-9) + 1)]
    ticks = [t for t in ticks if vmin - 1e-9 <= t <= vmax + 1e-9]
    if not ticks or abs(ticks[0] - vmin) > 1e-9 * max(1.0, abs(vmin)):
        ticks = [vmin, *[t for t in ticks if t - vmin > 0.5 * step]]
    if abs(ticks[-1] - vmax) > 1e-9 * max(1.0, abs(vmax)):
        ticks = [*[t for t in ticks if vmax - t > 0.5 * step], vmax]  # the end, not a crowded neighbour
    return ticks


@dataclass(frozen=True)
class ColourScale:
    """How one map's values became colours: linear from ``vmin`` to ``vmax`` (in ``unit``) onto
    ``colormap``; values beyond the ends get the end colours (``clipped``: some values lay above
    ``vmax``). ``quantity`` names what is shown (e.g. "disparity", "aleatoric standard deviation").

    Example:
        >>> scale = ColourScale(0.0, 5.0, "jet", "px", "absolute error", clipped=True)
        >>> scale.colorize(np.array([[0.0, 9.0]])).shape, scale.as_dict()["vmax"]
        ((1, 2, 3), 5.0)
    """

    vmin: float
    vmax: float
    colormap: str
    unit: str = "px"
    quantity: str = ""
    clipped: bool = False

    def colorize(self, values: Any, valid: Any = None, invalid_color: Colour = (0, 0, 0)) -> np.ndarray:
        """(H, W) values → (H, W, 3) uint8 RGB on this scale (see :func:`colorize`)."""
        return colorize(values, self.vmin, self.vmax, self.colormap, valid, invalid_color)

    def as_dict(self) -> dict[str, Any]:
        """The scale as plain JSON values (the code of value v is round(255·(v − vmin)/(vmax − vmin)),
        clipped to 0–255, looked up in the OpenCV colour map)."""
        return {"quantity": self.quantity, "unit": self.unit, "colormap": f"opencv {self.colormap}",
                "vmin": float(self.vmin), "vmax": float(self.vmax), "clipped_above_vmax": bool(self.clipped)}


def _finite(values: np.ndarray, valid: Any = None) -> np.ndarray:
    keep = np.isfinite(values)
    if valid is not None:
        keep &= _as_map(valid, "valid").astype(bool)
    return values[keep]


def _scale_top(top: float, round_up: bool) -> float:
    """The top of a scale whose largest shown value is ``top``: rounded up by :func:`nice_ceil`, or exactly
    (1 where ``top`` is not > 0)."""
    return nice_ceil(top) if round_up else (top if top > 0 else 1.0)


def disparity_scale(disparity: Any, valid: Any = None, max_disparity: float | None = None,
                    colormap: str = "magma", round_up: bool = True, also: Sequence[Any] = ()) -> ColourScale:
    """The 0–``max_disparity`` px scale of one or more disparity maps (H, W): by default the largest
    valid value of ``disparity`` rounded up by :func:`nice_ceil` (``round_up=False``: exactly);
    ``clipped`` says whether ``disparity`` or any map in ``also`` (all its finite values) exceeds it.

    Example:
        >>> scale = disparity_scale(np.array([[3.0, 29.9]]), also=[np.array([[31.0]])])
        >>> scale.vmax, scale.clipped
        (30.0, True)
    """
    values = _finite(_as_map(disparity, "disparity").astype(np.float64), valid)
    if max_disparity is None:
        max_disparity = _scale_top(float(values.max()) if values.size else 1.0, round_up)
    others = [_finite(_as_map(m, "disparity").astype(np.float64)) for m in also]
    clipped = any(bool((v > max_disparity).any()) for v in [values, *others])
    return ColourScale(0.0, float(max_disparity), colormap, "px", "disparity", clipped)


def uncertainty_scale(std: Any, valid: Any = None, vmax: float | None = None, percentile: float = 99.0,
                      colormap: str = "inferno", quantity: str = "standard deviation",
                      round_up: bool = True) -> ColourScale:
    """The 0–``vmax`` px scale of a standard-deviation map (H, W): by default its ``percentile``-th
    percentile (so a few huge values do not wash the picture out), rounded up by :func:`nice_ceil`
    (``round_up=False``: exactly).

    Example:
        >>> scale = uncertainty_scale(np.concatenate([np.linspace(0, 0.9, 999), [50.0]])[None])
        >>> scale.vmax, scale.clipped
        (1.0, True)
    """
    values = _finite(_as_map(std, "std").astype(np.float64), valid)
    if vmax is None:
        vmax = _scale_top(float(np.percentile(values, percentile)) if values.size else 1.0, round_up)
    return ColourScale(0.0, float(vmax), colormap, "px", quantity, bool((values > vmax).any()))


def standard_deviation(variance: Any) -> np.ndarray:
    """(H, W) float64 square root of a variance map (px² → px); negative values count as 0, non-finite
    ones stay NaN.

    Example:
        >>> standard_deviation(np.array([[4.0, -1.0, np.inf]])).tolist()
        [[2.0, 0.0, nan]]
    """
    array = _as_map(variance, "variance").astype(np.float64)
    return np.sqrt(np.maximum(array, 0.0), where=np.isfinite(array), out=np.full(array.shape, np.nan))


def _text_scale(height: int) -> float:
    return cv2.getFontScaleFromHeight(_FONT, max(1, int(height)), 1)


def _text_width(text: str, height: int) -> int:
    return cv2.getTextSize(text, _FONT, _text_scale(height), 1)[0][0]


def _put_text(canvas: np.ndarray, text: str, left: int, top: int, width: int, height: int, colour: Colour,
              text_height: int | None = None, align: str = "left") -> None:
    """Write ``text`` inside the box (top, left, height × width), at most ``text_height`` pixels tall
    (default: 55 % of the box), shrunk until it fits; nothing is drawn outside the box."""
    if width < 2 or height < 2 or not text:
        return
    scale = _text_scale(text_height if text_height is not None else max(1, int(height * 0.55)))
    while True:  # the height is that of tall letters and descenders, so that one size fits every line
        text_w = cv2.getTextSize(text, _FONT, scale, 1)[0][0]
        (_, text_h), baseline = cv2.getTextSize("Ag|()", _FONT, scale, 1)
        if (text_w <= width - 4 and text_h + baseline + 2 <= height) or scale < 0.2:
            break
        scale *= 0.85
    x = {"left": 2, "center": (width - text_w) // 2, "right": width - text_w - 2}[align]
    # draw on a copy of the box so that nothing can spill onto the neighbours
    box = canvas[top:top + height, left:left + width].copy()
    y = min(height - baseline - 1, (height + text_h) // 2)
    cv2.putText(box, text, (max(0, x), y), _FONT, scale, tuple(int(c) for c in colour), 1, cv2.LINE_AA)
    canvas[top:top + height, left:left + width] = box


def _tick_label(value: float) -> str:
    return f"{round(value, 6):g}"


def colorbar(scale: ColourScale, width: int, caption: str | None = None, invalid: tuple[Colour, str] | None = None,
             text_height: int = 11, background: Colour = (255, 255, 255),
             text_color: Colour = (0, 0, 0)) -> np.ndarray:
    """A horizontal colour bar ``width`` pixels wide: the colour map from ``scale.vmin`` (left) to
    ``scale.vmax`` (right) with ticks and labels, the top label marked ``+`` when the map is clipped
    there, and a caption below (default: quantity and unit, "clipped at vmax" when clipped).

    The bar itself fills rows ``2 : 2 + text_height`` and columns ``m : m + n`` (``m`` = its left
    margin, the first column not ``background``); column ``m + i`` shows the value
    ``vmin + i·(vmax − vmin)/(n − 1)``. ``invalid`` = (colour, label) adds a swatch right of the bar
    saying what that colour means (e.g. no ground truth).

    Returns:
        (h, width, 3) uint8 RGB, h = 4 · ``text_height`` or so.

    Example:
        >>> strip = colorbar(ColourScale(0.0, 5.0, "jet", "px", "absolute error", clipped=True), 200)
        >>> strip.shape[1], strip.dtype.name
        (200, 'uint8')
    """
    text_height = max(4, int(text_height))
    bar_top, bar_h, tick_h = 2, text_height, max(2, text_height // 4)
    label_top = bar_top + bar_h + tick_h
    label_h = text_height + max(3, text_height // 3) + 3
    height = label_top + 2 * label_h + 1
    strip = np.empty((height, int(width), 3), np.uint8)
    strip[:] = np.asarray(background, np.uint8)
    ink = tuple(int(c) for c in text_color)
    last = _tick_label(scale.vmax) + ("+" if scale.clipped else "")
    margin = max(2, _text_width(last, text_height) // 2 + 2)  # half an end label fits beside the bar
    margin = min(margin, max(0, (int(width) - 2) // 2))  # a narrow strip keeps a bar of 2 columns or more
    if width < 2:
        return strip
    right = width - margin
    if invalid is not None:  # the swatch and its label take the right end
        swatch_label = f"= {invalid[1]}"
        swatch_w = bar_h + 3 + _text_width(swatch_label, text_height) + 2
        if right - margin - swatch_w - 2 * margin >= 20:
            swatch_left = width - swatch_w - 2
            strip[bar_top:bar_top + bar_h, swatch_left:swatch_left + bar_h] = np.asarray(invalid[0], np.uint8)
            cv2.rectangle(strip, (swatch_left, bar_top), (swatch_left + bar_h - 1, bar_top + bar_h - 1), ink, 1)
            _put_text(strip, swatch_label, swatch_left + bar_h + 1, 0, width - swatch_left - bar_h - 1,
                      bar_h + 4, text_color, text_height)
            right = swatch_left - 2 * margin
    n = max(2, right - margin)
    values = scale.vmin + (scale.vmax - scale.vmin) * np.arange(n) / (n - 1)
    strip[bar_top:bar_top + bar_h, margin:margin + n] = scale.colorize(values[None])[0][None]
    span = scale.vmax - scale.vmin
    room = max(_text_width(last, text_height), _text_width(_tick_label(scale.vmin), text_height)) + text_height
    ticks = nice_ticks(scale.vmin, scale.vmax, max(1, min(6, n // room)))  # labels a label's width apart
    taken = -1  # the right end of the last label drawn, so that labels never overlap
    for index, tick in enumerate(ticks):
        x = min(width - 1, margin + (round((tick - scale.vmin) / span * (n - 1)) if span > 0 else 0))
        strip[bar_top + bar_h:label_top, x] = np.asarray(text_color, np.uint8)
        label = last if index == len(ticks) - 1 else _tick_label(tick)
        label_w = _text_width(label, text_height) + 4
        left = min(max(0, x - label_w // 2), width - label_w)
        if left > taken or index == len(ticks) - 1:
            _put_text(strip, label, left, label_top, label_w, label_h, text_color, text_height, align="center")
            taken = left + label_w
    if caption is None:
        caption = f"{scale.quantity} ({scale.unit})" if scale.quantity else scale.unit
        if scale.clipped:
            caption += f", clipped at {_tick_label(scale.vmax)}"
    _put_text(strip, caption, 0, label_top + label_h, width, label_h, text_color, text_height, align="center")
    return strip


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
               text_color: Colour = (0, 0, 0), footers: Sequence[np.ndarray | None] | None = None,
               heading: str | Sequence[str] | None = None) -> np.ndarray:
    """Tile images in a grid (row by row) with a title above each and, optionally, a footer strip
    (e.g. a :func:`colorbar`) below each and heading lines above the grid.

    All tiles are resized to the first image's size (H, W). ``columns`` defaults to all in one row.
    ``footers`` (one per image, None for none) are uint8 RGB strips W pixels wide, placed unscaled;
    every cell gets the height of the tallest. ``heading``: the first line is drawn larger (the
    figure's title), the others as notes.

    Returns:
        uint8 RGB.

    Example:
        >>> make_panel([np.zeros((10, 20, 3), np.uint8)] * 2, ["a", "b"], title_height=12, gap=2).shape
        (26, 46, 3)
    """
    if not images:
        raise ValueError("make_panel needs at least one image")
    if titles is not None and len(titles) != len(images):
        raise ValueError(f"{len(titles)} titles for {len(images)} images")
    if footers is not None and len(footers) != len(images):
        raise ValueError(f"{len(footers)} footers for {len(images)} images")
    tiles = [to_rgb_uint8(image) for image in images]
    height, width = tiles[0].shape[:2]
    tiles = [t if t.shape[:2] == (height, width) else cv2.resize(t, (width, height), interpolation=cv2.INTER_AREA)
             for t in tiles]
    strips = [None if f is None else to_rgb_uint8(f) for f in (footers or [None] * len(tiles))]
    for strip in strips:
        if strip is not None and strip.shape[1] != width:
            raise ValueError(f"footers must be {width} pixels wide (the tiles' width), got {strip.shape[1]}")
    footer = max((strip.shape[0] for strip in strips if strip is not None), default=0)
    columns = len(tiles) if columns is None else max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    header = title_height if titles is not None else 0
    cell_h, cell_w = header + height + footer, width
    canvas = np.empty((rows * cell_h + (rows + 1) * gap, columns * cell_w + (columns + 1) * gap, 3), np.uint8)
    canvas[:] = np.asarray(background, dtype=np.uint8)
    for index, tile in enumerate(tiles):
        row, col = divmod(index, columns)
        top = gap + row * (cell_h + gap)
        left = gap + col * (cell_w + gap)
        canvas[top + header:top + header + height, left:left + width] = tile
        if strips[index] is not None:
            strip = strips[index]
            canvas[top + header + height:top + header + height + strip.shape[0], left:left + width] = strip
        if titles is not None:
            _draw_title(canvas, str(titles[index]), left, top, width, header, text_color)
    if heading is None:
        return canvas
    lines = [heading] if isinstance(heading, str) else list(heading)
    bands = []
    for number, line in enumerate(lines):
        band_h = round(title_height * (1.0 if number == 0 else 0.7))
        band = np.empty((band_h, canvas.shape[1], 3), np.uint8)
        band[:] = np.asarray(background, dtype=np.uint8)
        _put_text(band, str(line), gap, 0, canvas.shape[1] - 2 * gap, band_h, text_color, round(band_h * 0.6))
        bands.append(band)
    return np.concatenate([*bands, canvas])


def _draw_title(canvas: np.ndarray, text: str, left: int, top: int, width: int, header: int, colour: Colour) -> None:
    """Write ``text`` inside the header box (top, left, header × width), shrunk until it fits."""
    _put_text(canvas, text, left, top, width, header, colour)


def _bar_text_height(width: int) -> int:
    """The colour bars' text height for tiles ``width`` pixels wide."""
    return int(min(14, max(8, width // 28)))


def error_comparison_panel(left: Any, predictions: Mapping[str, Any], target: Any, valid: Any = None,
                           max_error: float = 5.0, columns: int | None = None, colorbars: bool = True,
                           no_ground_truth_color: Colour = NO_GROUND_TRUTH_COLOR) -> np.ndarray:
    """The paper's side-by-side error figure: the left image, then one error map per method
    (name → predicted disparity (H, W)), all on the same 0–``max_error`` px scale (clipped there),
    each with its colour bar; pixels outside ``valid`` show ``no_ground_truth_color``.

    Example:
        >>> target = np.full((8, 16), 5.0)
        >>> error_comparison_panel(np.zeros((8, 16, 3), np.uint8), {"a": target + 1}, target).shape[1]
        50
    """
    left_image = to_rgb_uint8(left)
    target_map = _as_map(target, "target")
    errors = {str(name): np.abs(_as_map(prediction, str(name)) - target_map)
              for name, prediction in predictions.items()}
    clipped = any(bool((_finite(e, valid) > max_error).any()) for e in errors.values())
    scale = ColourScale(0.0, float(max_error), "jet", "px", "absolute error", clipped)
    images, titles = [left_image], ["Left image"]
    strips: list[np.ndarray | None] = [None]
    width = left_image.shape[1]
    for name, error in errors.items():
        images.append(scale.colorize(error, valid, no_ground_truth_color))
        titles.append(name)
        strips.append(colorbar(scale, width, f"|prediction - ground truth| (px), clipped at {max_error:g}",
                               (no_ground_truth_color, "no ground truth") if valid is not None else None,
                               _bar_text_height(width)))
    return make_panel(images, titles, columns=columns, footers=strips if colorbars else None)


@dataclass(frozen=True)
class PanelTile:
    """One tile of :func:`uncertainty_panel`: the picture (H, W, 3), its title, the scale of its
    colours (None for the photograph), the caption of its bar and what ``invalid`` colour it shows."""

    image: np.ndarray
    title: str
    scale: ColourScale | None = None
    caption: str | None = None
    invalid: tuple[Colour, str] | None = None


def uncertainty_tiles(
    left: Any, prediction: Any, target: Any | None = None, valid: Any = None,
    aleatoric: Any | None = None, epistemic: Any | None = None,
    max_disparity: float | None = None, max_error: float = 5.0, *,
    output_name: str | None = None, variance: bool = True, uncertainty_max: float | None = None,
    shared_uncertainty_scale: bool = False, no_ground_truth_color: Colour = NO_GROUND_TRUTH_COLOR,
) -> list[PanelTile]:
    """The tiles of :func:`uncertainty_panel` (same arguments) with the scales they were drawn on.

    Example:
        >>> d = np.linspace(1, 20, 12).reshape(3, 4)
        >>> [t.title for t in uncertainty_tiles(np.zeros((3, 4, 3)), d, d, output_name="fused")]
        ['Left image', 'Prediction: fused', 'Ground truth', 'Error of fused']
    """
    prediction_map = _as_map(prediction, "prediction").astype(np.float64)
    target_map = None if target is None else _as_map(target, "target").astype(np.float64)
    if target_map is not None:
        disparity = disparity_scale(target_map, valid, max_disparity, also=[prediction_map])
    else:
        disparity = disparity_scale(prediction_map, None, max_disparity)
    shown = output_name or "prediction"
    same = ", same scale as ground truth" if target_map is not None else ""
    title = f"Prediction: {output_name}" if output_name else "Prediction"
    tiles = [PanelTile(to_rgb_uint8(left), "Left image"),
             PanelTile(disparity.colorize(prediction_map), title, disparity, f"disparity (px){same}")]
    if target_map is not None:
        no_truth = (no_ground_truth_color, "no ground truth")
        error = np.abs(prediction_map - target_map)
        clipped = bool((_finite(error, valid) > max_error).any())
        error_scale = ColourScale(0.0, float(max_error), "jet", "px", "absolute error", clipped)
        tiles += [PanelTile(disparity.colorize(target_map, valid, no_ground_truth_color), "Ground truth", disparity,
                            "disparity (px), same scale as prediction", no_truth),
                  PanelTile(error_scale.colorize(error, valid, no_ground_truth_color), f"Error of {shown}",
                            error_scale, f"|prediction - ground truth| (px), clipped at {max_error:g}", no_truth)]
    stds = {name: standard_deviation(value) if variance else _as_map(value, name).astype(np.float64)
            for name, value in (("Aleatoric", aleatoric), ("Epistemic", epistemic)) if value is not None}
    scales = {name: uncertainty_scale(std, vmax=uncertainty_max, quantity=f"{name.lower()} standard deviation")
              for name, std in stds.items()}
    if shared_uncertainty_scale and scales and uncertainty_max is None:
        top = max(scale.vmax for scale in scales.values())
        scales = {name: uncertainty_scale(std, vmax=top, quantity=scales[name].quantity) for name, std in stds.items()}
    for name, std in stds.items():
        scale = scales[name]
        own = "" if shared_uncertainty_scale or uncertainty_max is not None or len(stds) == 1 else ", own scale"
        clip = f", clipped at {_tick_label(scale.vmax)}" if scale.clipped else ""
        tiles.append(PanelTile(scale.colorize(std), f"{name} uncertainty", scale,
                               f"standard deviation (px){own}{clip}"))
    return tiles


def uncertainty_panel(
    left: Any, prediction: Any, target: Any | None = None, valid: Any = None,
    aleatoric: Any | None = None, epistemic: Any | None = None,
    max_disparity: float | None = None, max_error: float = 5.0, columns: int | None = 3, *,
    output_name: str | None = None, heading: str | Sequence[str] | None = None, variance: bool = True,
    uncertainty_max: float | None = None, shared_uncertainty_scale: bool = False,
    no_ground_truth_color: Colour = NO_GROUND_TRUTH_COLOR, colorbars: bool = True,
) -> np.ndarray:
    """Side-by-side maps of one prediction, each titled and with a colour bar in px: left image,
    prediction, ground truth, error, aleatoric and epistemic uncertainty (those given).

    Args:
        left: the left image, (H, W, 3) or (H, W); the maps (H, W) are resized to its size.
        prediction, target: disparities (px), shown on one scale from 0 to ``max_disparity``
            (default: the largest valid ground truth, else prediction, rounded up by :func:`nice_ceil`).
        valid: where ``target`` holds ground truth; elsewhere the ground truth and error tiles show
            ``no_ground_truth_color``, which their bars explain.
        aleatoric, epistemic: variances (px², e.g. the NIG's ``β/(α−1)``), shown as standard deviations
            (px); ``variance=False``: already standard deviations. Each map's scale runs from 0 to its
            99th percentile, rounded up (``shared_uncertainty_scale``: the larger top for both;
            ``uncertainty_max``: that top for both), and says so on its bar.
        max_error: the error scale's top (px); larger errors are clipped to it, as its bar says.
        output_name: which output is shown (e.g. "fused (MyFusion)"), in the prediction and error titles.
        heading: the figure's title line (e.g. model and EPE), then note lines, above the tiles.

    Returns:
        uint8 RGB (see :func:`make_panel`).

    Example:
        >>> d = np.linspace(1, 20, 12 * 16).reshape(12, 16)
        >>> uncertainty_panel(np.zeros((12, 16, 3)), d, d, aleatoric=d / 10, columns=2).shape[1]
        50
    """
    tiles = uncertainty_tiles(left, prediction, target, valid, aleatoric, epistemic, max_disparity, max_error,
                              output_name=output_name, variance=variance, uncertainty_max=uncertainty_max,
                              shared_uncertainty_scale=shared_uncertainty_scale,
                              no_ground_truth_color=no_ground_truth_color)
    width = tiles[0].image.shape[1]
    footers = [None if t.scale is None else colorbar(t.scale, width, t.caption, t.invalid, _bar_text_height(width))
               for t in tiles] if colorbars else None
    return make_panel([t.image for t in tiles], [t.title for t in tiles], columns=columns, footers=footers,
                      heading=heading)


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
