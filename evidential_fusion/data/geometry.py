"""Rectified-stereo geometry on NumPy maps: out-of-view pixels, L/R consistency, warping.

Convention: a left pixel at column x with disparity d sees the point that the right camera images at
column ``x − d``; a right pixel at x with right-view disparity d sees the left column ``x + d``.
Columns are pixel centres 0 … W−1.
"""

from __future__ import annotations

import cv2
import numpy as np


def _columns(width: int) -> np.ndarray:
    return np.arange(width, dtype=np.float32)[None, :]


def left_out_of_view(disparity: np.ndarray) -> np.ndarray:
    """(H, W) bool: left pixels whose match ``x − d`` lies left of the right image (``x − d < 0``)."""
    return _columns(disparity.shape[1]) - disparity < 0


def right_out_of_view(disparity_right: np.ndarray) -> np.ndarray:
    """(H, W) bool: right pixels whose match ``x + d`` lies right of the left image (``> W − 1``)."""
    width = disparity_right.shape[1]
    return _columns(width) + disparity_right > width - 1


def occlusion_from_consistency(
    disparity: np.ndarray,
    disparity_right: np.ndarray,
    valid: np.ndarray | None = None,
    valid_right: np.ndarray | None = None,
    threshold: float = 1.0,
) -> np.ndarray:
    """Left occlusion estimated by a left/right consistency check (for datasets without masks).

    A left pixel is marked occluded when its match falls outside the right image, or when the right
    disparity at the nearest matching column (``round(x − d)``) differs from ``d`` by more than
    ``threshold`` px or has no ground truth. This is an estimate: thin structures and slanted surfaces
    can be misjudged within about one pixel of a depth edge.

    Args:
        disparity, disparity_right: (H, W) float left/right-view disparities.
        valid, valid_right: (H, W) bool ground-truth masks (default: finite values).

    Returns:
        (H, W) bool, False wherever the left pixel itself has no ground truth.
    """
    height, width = disparity.shape
    if valid is None:
        valid = np.isfinite(disparity)
    if valid_right is None:
        valid_right = np.isfinite(disparity_right)
    target = np.rint(_columns(width) - np.where(valid, disparity, 0)).astype(np.int64)
    outside = (target < 0) | (target > width - 1)
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    clipped = np.clip(target, 0, width - 1)
    matched = disparity_right[rows, clipped]
    matched_valid = valid_right[rows, clipped]
    inconsistent = ~matched_valid | ~(np.abs(matched - disparity) <= threshold)
    return valid & (outside | inconsistent)


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Resample the right image at ``(x − d, y)`` for every left pixel: the left view it predicts.

    Args:
        right: (H, W) or (H, W, C) image (uint8 or float32).
        disparity: (H, W) left-view disparity.

    Returns:
        float32 image of the same shape as ``right``; pixels whose match is outside are 0.
    """
    height, width = disparity.shape
    map_x = (_columns(width) - disparity.astype(np.float32)).astype(np.float32)
    map_y = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width)).copy()
    source = right.astype(np.float32)
    return cv2.remap(source, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
