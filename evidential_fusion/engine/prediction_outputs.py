"""What a predicted pair's outputs are: their file names, the confidence filter, the legend that states
what every file holds, and the bytes of every file (see :mod:`.predict` for the table of outputs).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from evidential_fusion.data.kitti_png import KITTI_DISPARITY_SCALE, encode_kitti_disparity
from evidential_fusion.data.pfm import encode_pfm
from evidential_fusion.viz import ColourScale, disparity_scale, standard_deviation, uncertainty_scale

from .output_files import encode_npy, encode_png

UNCERTAINTY_KINDS = ("aleatoric", "epistemic", "variance")
_MAX_KITTI_DISPARITY = np.iinfo(np.uint16).max / KITTI_DISPARITY_SCALE


@dataclass(frozen=True)
class PairPrediction:
    """The fused prediction of one pair, float32 NumPy (H, W) each; ``keep`` is False where filtered."""

    disparity: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray
    keep: np.ndarray
    interval: tuple[np.ndarray, np.ndarray] | None = None  # (low, high) of the central predictive interval

    @property
    def variance(self) -> np.ndarray:
        return self.aleatoric + self.epistemic


def confidence_mask(aleatoric: np.ndarray, epistemic: np.ndarray, max_uncertainty: float | None,
                    kind: str = "variance") -> np.ndarray:
    """(H, W) bool: True where the chosen uncertainty is ≤ ``max_uncertainty`` (all True if None)."""
    if kind not in UNCERTAINTY_KINDS:
        raise ValueError(f"uncertainty kind must be one of {UNCERTAINTY_KINDS}, got {kind!r}")
    if max_uncertainty is None:
        return np.ones(aleatoric.shape, dtype=bool)
    value = {"aleatoric": aleatoric, "epistemic": epistemic, "variance": aleatoric + epistemic}[kind]
    return np.isfinite(value) & (value <= max_uncertainty)


def output_names(name: str, interval: float | None = None) -> dict[str, str]:
    """Output kind → file name for the pair ``name`` (with ``interval``, e.g. 0.9, its bounds too)."""
    bounds = {} if interval is None else {
        f"interval_{side}_{kind}": f"{name}_interval{100 * interval:g}_{side}.{kind}"
        for side in ("low", "high") for kind in ("pfm", "npy")}
    return bounds | {
        "disparity_pfm": f"{name}_disp.pfm",
        "disparity_png16": f"{name}_disp.png",
        "disparity_color": f"{name}_disp_color.png",
        "aleatoric_pfm": f"{name}_aleatoric.pfm",
        "aleatoric_npy": f"{name}_aleatoric.npy",
        "aleatoric_color": f"{name}_aleatoric_color.png",
        "epistemic_pfm": f"{name}_epistemic.pfm",
        "epistemic_npy": f"{name}_epistemic.npy",
        "epistemic_color": f"{name}_epistemic_color.png",
        "legend": f"{name}_legend.json",
    }


_PFM = "PFM 'Pf' (one channel), float32 little-endian, (H, W); rows stored bottom first as PFM requires"
_NPY = "NumPy .npy, float32, (H, W), top row first"


def _colour_png(scale: ColourScale, invalid: str | None = None) -> dict[str, object]:
    """The legend entry of an 8-bit RGB colour picture drawn on ``scale``."""
    entry: dict[str, object] = {**scale.as_dict(), "encoding": "8-bit RGB PNG; value v has the colour of code "
                                "round(255 * (v - vmin) / (vmax - vmin)), clipped to 0..255, in the colour map"}
    if invalid is not None:
        entry |= {"invalid": invalid, "invalid_rgb": [0, 0, 0]}
    return entry


def size_legend(shape: tuple[int, int], input_size: tuple[int, int] | None = None,
                scale: float = 1.0) -> dict[str, object]:
    """The legend's ``size`` entry: the (h, w) ``shape`` of the maps, the input's (H, W) (default: the
    maps'), the scale the model ran at, and the factors from a map's pixels to the input's.

    Example:
        >>> size = size_legend((100, 150), (20000, 30000), 0.005)
        >>> size["maps_at"], size["x_to_input"], size["y_to_input"]
        ('processed', 200.0, 200.0)
        >>> size_legend((24, 40))["maps_at"]
        'input'
    """
    height, width = int(shape[0]), int(shape[1])
    input_h, input_w = (height, width) if input_size is None else (int(input_size[0]), int(input_size[1]))
    return {"maps_at": "input" if (height, width) == (input_h, input_w) else "processed",
            "height": height, "width": width, "input_height": input_h, "input_width": input_w,
            "scale": float(scale), "x_to_input": input_w / width, "y_to_input": input_h / height}


def _size_note(size: Mapping[str, object]) -> str:
    """The legend's note on the maps' resolution and units (see :func:`size_legend`)."""
    if size["maps_at"] == "input":
        return "all maps at the input images' resolution; disparities and bounds in px, variances in px^2"
    return (f"all maps at the processed resolution {size['height']}x{size['width']} (the input's "
            f"{size['input_height']}x{size['input_width']} at scale {size['scale']:g}, the size the model ran at); "
            "disparities and bounds in px of that resolution (times size.x_to_input for px of the input), "
            "variances in its px^2 (times size.x_to_input squared); map pixel (i, j) covers the input's rows "
            "i*y_to_input to (i+1)*y_to_input and columns j*x_to_input to (j+1)*x_to_input")


def prediction_legend(name: str, shape: tuple[int, int], disparity: ColourScale,
                      uncertainties: Mapping[str, ColourScale], max_uncertainty: float | None = None,
                      uncertainty_kind: str = "variance", filtered: int = 0,
                      interval: float | None = None, input_size: tuple[int, int] | None = None,
                      scale: float = 1.0) -> dict[str, object]:
    """The ``NAME_legend.json`` content of one pair: per output file its quantity, unit, encoding and
    invalid marker, the colour scales (``disparity``, and ``uncertainties`` = kind → scale of the
    standard deviation) that its pictures were drawn on, and the maps' (h, w) ``shape`` beside the
    input's ``input_size`` (H, W; default the maps') and the ``scale`` (:func:`size_legend`).

    Example:
        >>> from evidential_fusion.viz import ColourScale
        >>> std = ColourScale(0.0, 2.0, "inferno", "px", "aleatoric standard deviation")
        >>> legend = prediction_legend("im0", (2, 3), ColourScale(0.0, 30.0, "magma", "px", "disparity"),
        ...                            {"aleatoric": std, "epistemic": std})
        >>> legend["files"]["im0_disp.png"]["scale"], legend["files"]["im0_aleatoric_color.png"]["vmax"]
        (256.0, 2.0)
    """
    names = output_names(name, interval)
    invalid = "NaN where filtered by the confidence filter or not finite"
    files: dict[str, dict[str, object]] = {
        names["disparity_pfm"]: {"quantity": "fused disparity", "unit": "px", "encoding": _PFM, "invalid": invalid},
        names["disparity_png16"]: {
            "quantity": "fused disparity", "unit": "px", "scale": KITTI_DISPARITY_SCALE,
            "encoding": f"16-bit grey PNG (KITTI): value = round({KITTI_DISPARITY_SCALE:g} * d), "
                        f"d = value / {KITTI_DISPARITY_SCALE:g}; d clipped to 0..{_MAX_KITTI_DISPARITY:.3f} px, a kept "
                        "d below 1/256 px stored as 1",
            "invalid": "value 0 (filtered or not finite)"},
        names["disparity_color"]: _colour_png(disparity, "filtered or not finite") | {"quantity": "fused disparity"},
    }
    variances = {"aleatoric": "beta / (alpha - 1)", "epistemic": "beta / (gamma * (alpha - 1))"}
    for kind, formula in variances.items():
        quantity = f"{kind} variance {formula} of the fused NIG (not filtered)"
        files[names[f"{kind}_pfm"]] = {"quantity": quantity, "unit": "px^2", "encoding": _PFM}
        files[names[f"{kind}_npy"]] = {"quantity": quantity, "unit": "px^2", "encoding": _NPY}
        entry = _colour_png(uncertainties[kind])
        entry["quantity"] = f"{kind} standard deviation sqrt({formula}) (not filtered)"
        files[names[f"{kind}_color"]] = entry
    if interval is not None:
        for side in ("low", "high"):
            quantity = (f"{'lower' if side == 'low' else 'upper'} bound of the central {interval:g} predictive "
                        "interval of the fused disparity (recalibrated when the model carries a calibration; not "
                        "filtered)")
            files[names[f"interval_{side}_pfm"]] = {"quantity": quantity, "unit": "px", "encoding": _PFM}
            files[names[f"interval_{side}_npy"]] = {"quantity": quantity, "unit": "px", "encoding": _NPY}
    confidence = None if max_uncertainty is None else {
        "uncertainty": uncertainty_kind, "max_variance": float(max_uncertainty), "unit": "px^2",
        "filtered_pixels": int(filtered)}
    size = size_legend(shape, input_size, scale)
    return {"pair": name, "height": int(shape[0]), "width": int(shape[1]), "note": _size_note(size),
            "size": size, "confidence_filter": confidence, "files": files}


def encode_prediction(prediction: PairPrediction, name: str, max_disparity: float | None = None,
                      interval: float | None = None, max_uncertainty: float | None = None,
                      uncertainty_kind: str = "variance", input_size: tuple[int, int] | None = None,
                      scale: float = 1.0) -> dict[str, bytes]:
    """File name → bytes of every output of one pair (see the module docstring), the legend
    ``NAME_legend.json`` included (``max_uncertainty``/``uncertainty_kind``: the filter it states;
    ``input_size``/``scale``: the input's (H, W) and the scale, for maps at the processed size)."""
    disparity = prediction.disparity.astype(np.float32)
    keep = prediction.keep & np.isfinite(disparity)
    filtered = np.where(keep, disparity, np.float32(np.nan)).astype(np.float32)
    clipped = np.clip(np.where(keep, disparity, 0.0), 0.0, _MAX_KITTI_DISPARITY)
    names = output_names(name)
    # the top is each map's largest kept value unless given, exactly (no rounding), as before the legend
    disparity_colours = disparity_scale(disparity, keep, max_disparity, round_up=False)
    contents = {
        names["disparity_pfm"]: encode_pfm(filtered),
        names["disparity_png16"]: encode_png(encode_kitti_disparity(clipped, keep)),
        names["disparity_color"]: encode_png(disparity_colours.colorize(disparity, keep)),
    }
    scales = {}
    for kind in ("aleatoric", "epistemic"):
        values = getattr(prediction, kind).astype(np.float32)
        contents[names[f"{kind}_pfm"]] = encode_pfm(values)
        contents[names[f"{kind}_npy"]] = encode_npy(values)
        std = standard_deviation(values)
        scales[kind] = uncertainty_scale(std, quantity=f"{kind} standard deviation")
        contents[names[f"{kind}_color"]] = encode_png(scales[kind].colorize(std))
    if interval is not None and prediction.interval is not None:
        bounds = output_names(name, interval)
        for side, values in zip(("low", "high"), prediction.interval):
            values = values.astype(np.float32)
            contents[bounds[f"interval_{side}_pfm"]] = encode_pfm(values)
            contents[bounds[f"interval_{side}_npy"]] = encode_npy(values)
    legend = prediction_legend(name, disparity.shape, disparity_colours, scales, max_uncertainty, uncertainty_kind,
                               int((~keep).sum()), interval if prediction.interval is not None else None,
                               input_size, scale)
    contents[names["legend"]] = (json.dumps(legend, indent=2, allow_nan=False) + "\n").encode()
    return contents
