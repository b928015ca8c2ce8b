"""Classical stereo matching as a reference beside the learnt models: OpenCV semi-global matching.

Example:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> right = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    >>> left = np.roll(right, 4, axis=1)  # every pixel 4 px to the right: disparity 4
    >>> disparity = sgbm_disparity(left, right, max_disparity=16)
    >>> bool(np.median(disparity[:, 24:]) == 4.0), disparity.shape
    (True, (64, 96))
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .contract import SGBM_MAX_DISPARITY


def sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disparity: float = SGBM_MAX_DISPARITY) -> np.ndarray:
    """OpenCV semi-global block matching (3-way, 5×5 blocks) on uint8 RGB (H, W, 3) → (H, W) float32,
    searching ``max_disparity`` rounded up to a multiple of 16 (at most the image width allows).

    Pixels SGBM leaves invalid are filled along their row with the smaller of the nearest valid values
    to the left and right (the usual background fill), so every pixel gets a disparity.
    """
    return fill_invalid_rows(sgbm_matches(left, right, max_disparity))


def sgbm_matches(left: np.ndarray, right: np.ndarray, max_disparity: float = SGBM_MAX_DISPARITY) -> np.ndarray:
    """The matches of :func:`sgbm_disparity` before the fill: (H, W) float32, NaN where SGBM's own checks
    (left-right consistency, uniqueness, speckle filter) rejected the match.

    Example:
        >>> rng = np.random.default_rng(1)
        >>> right = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
        >>> matches = sgbm_matches(np.roll(right, 4, axis=1), right, max_disparity=16)
        >>> bool(np.isnan(matches[:, :16]).any()), float(np.nanmedian(matches[:, 24:]))
        (True, 4.0)
    """
    block = 5
    widest = max(16, (left.shape[1] - 1) // 16 * 16)  # OpenCV needs numDisparities < image width
    count = min(widest, max(16, math.ceil(max_disparity / 16) * 16))
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=count, blockSize=block,
                                    P1=8 * 3 * block**2, P2=32 * 3 * block**2, disp12MaxDiff=1,
                                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    gray = [cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) for image in (left, right)]
    disparity = matcher.compute(gray[0], gray[1]).astype(np.float32) / 16.0
    return np.where(disparity >= 0, disparity, np.nan).astype(np.float32)


def fill_invalid_rows(disparity: np.ndarray) -> np.ndarray:
    """Replace NaN by min(nearest valid to the left, nearest valid to the right) in each row (0 if a row
    has no valid value)."""
    height, width = disparity.shape
    columns = np.arange(width)
    valid = np.isfinite(disparity)
    left_index = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    right_index = np.flip(np.minimum.accumulate(np.flip(np.where(valid, columns, width), axis=1), axis=1), axis=1)
    rows = np.arange(height)[:, None]
    from_left = np.where(left_index >= 0, disparity[rows, np.clip(left_index, 0, width - 1)], np.inf)
    from_right = np.where(right_index < width, disparity[rows, np.clip(right_index, 0, width - 1)], np.inf)
    filled = np.where(valid, disparity, np.minimum(from_left, from_right))
    return np.where(np.isfinite(filled), filled, 0.0).astype(np.float32)
