"""Real stereo data that ships with scikit-image, converted to :class:`StereoSample` (works offline).

``load_sample("motorcycle")``: Middlebury 2014 *Motorcycle*, down-sampled 4× by scikit-image
(500 × 741). Its ground truth marks unknown pixels with +inf; they become ``valid = False`` (and
disparity 0). The calibration below is the one scikit-image documents for this down-sampled pair.
scikit-image is the optional extra ``sample``.
"""

from __future__ import annotations

import numpy as np

from evidential_fusion.data.middlebury import MiddleburyCalib
from evidential_fusion.data.optional import import_optional
from evidential_fusion.data.sample import StereoSample

_MOTORCYCLE_FOCAL = 994.978
_MOTORCYCLE_CX, _MOTORCYCLE_CY = 311.193, 254.877
_MOTORCYCLE_DOFFS = 31.086
_MOTORCYCLE_BASELINE_MM = 193.001


def _motorcycle_calib(height: int, width: int) -> MiddleburyCalib:
    def intrinsics(cx: float) -> np.ndarray:
        return np.array([[_MOTORCYCLE_FOCAL, 0.0, cx], [0.0, _MOTORCYCLE_FOCAL, _MOTORCYCLE_CY], [0.0, 0.0, 1.0]])

    return MiddleburyCalib(
        cam0=intrinsics(_MOTORCYCLE_CX), cam1=intrinsics(_MOTORCYCLE_CX + _MOTORCYCLE_DOFFS),
        width=width, height=height, doffs=_MOTORCYCLE_DOFFS, baseline=_MOTORCYCLE_BASELINE_MM,
    )


def _load_motorcycle() -> StereoSample:
    skimage_data = import_optional("skimage.data", extra="sample", feature='load_sample("motorcycle")')
    left, right, raw = skimage_data.stereo_motorcycle()
    raw = np.asarray(raw, dtype=np.float32)
    valid = np.isfinite(raw)
    disparity = np.where(valid, raw, np.float32(0.0)).astype(np.float32)
    height, width = disparity.shape
    return StereoSample(
        left=np.ascontiguousarray(left, dtype=np.uint8),
        right=np.ascontiguousarray(right, dtype=np.uint8),
        disparity=disparity,
        valid=valid,
        meta={"dataset": "middlebury2014", "name": "Motorcycle", "source": "skimage.data.stereo_motorcycle",
              "downsampled": 4, "calib": _motorcycle_calib(height, width)},
    )


_SAMPLES = {"motorcycle": _load_motorcycle}


def available_samples() -> tuple[str, ...]:
    """Names accepted by :func:`load_sample`."""
    return tuple(_SAMPLES)


def load_sample(name: str = "motorcycle") -> StereoSample:
    """Load a bundled real stereo pair by name (case-insensitive); see :func:`available_samples`."""
    key = name.lower()
    if key not in _SAMPLES:
        raise KeyError(f"unknown bundled sample {name!r}; available: {', '.join(available_samples())}")
    return _SAMPLES[key]()
