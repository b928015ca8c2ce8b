"""KITTI 2012/2015 disparity maps: 16-bit grey PNG, disparity = value / 256, value 0 = no ground truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from evidential_fusion.data.errors import DataFormatError

KITTI_DISPARITY_SCALE = 256.0
_MAX_CODE = np.iinfo(np.uint16).max


def decode_kitti_disparity(code: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convert stored uint16 codes (H, W) to ``(disparity float32 (H, W), valid bool (H, W))``.

    Invalid pixels (code 0) get disparity 0.
    """
    valid = code > 0
    disparity = code.astype(np.float32) / np.float32(KITTI_DISPARITY_SCALE)
    return disparity, valid


def encode_kitti_disparity(disparity: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Convert disparity (H, W) in pixels to uint16 codes ``round(d·256)``; invalid pixels → 0.

    ``valid`` defaults to ``isfinite(d) & (d > 0)``. A valid disparity that would round to code 0 is
    stored as 1 (1/256 px) so it stays valid.

    Raises:
        ValueError: a valid disparity is negative, non-finite or above 65535/256 ≈ 255.996 px.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"KITTI disparity must be (H, W), got {disparity.shape}")
    if valid is None:
        valid = np.isfinite(disparity) & (disparity > 0)
    valid = np.asarray(valid, dtype=bool)
    values = disparity[valid]
    if values.size and not (np.isfinite(values).all() and values.min() >= 0):
        raise ValueError("valid KITTI disparities must be finite and >= 0")
    if values.size and values.max() > _MAX_CODE / KITTI_DISPARITY_SCALE:
        raise ValueError(f"KITTI PNG holds disparities up to {_MAX_CODE / KITTI_DISPARITY_SCALE:.3f} px, "
                         f"got {values.max():.3f}")
    code = np.zeros(disparity.shape, dtype=np.uint16)
    code[valid] = np.clip(np.rint(values * KITTI_DISPARITY_SCALE), 1, _MAX_CODE).astype(np.uint16)
    return code


def read_kitti_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI disparity PNG; returns ``(disparity float32 (H, W), valid bool (H, W))``.

    Raises:
        FileNotFoundError: missing file.
        DataFormatError: undecodable file, or not a single-channel 16-bit PNG (an 8-bit file here
            almost always means a wrong folder, e.g. an image instead of a disparity map).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI disparity file not found: {path}")
    raw = np.fromfile(str(path), dtype=np.uint8)
    code = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if code is None:
        raise DataFormatError(f"{path}: OpenCV cannot decode this disparity PNG (corrupt or truncated)")
    if code.dtype != np.uint16 or code.ndim != 2:
        channels = 1 if code.ndim == 2 else code.shape[2]
        raise DataFormatError(
            f"{path}: KITTI disparity must be a 16-bit single-channel PNG, got {code.dtype} with "
            f"{channels} channel(s)"
        )
    return decode_kitti_disparity(code)


def write_kitti_disparity(path: str | Path, disparity: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write ``disparity`` as a KITTI 16-bit PNG; see :func:`encode_kitti_disparity`."""
    code = encode_kitti_disparity(disparity, valid)
    ok, encoded = cv2.imencode(".png", code)
    if not ok:
        raise OSError(f"OpenCV could not encode a 16-bit PNG for {path}")
    encoded.tofile(str(path))
