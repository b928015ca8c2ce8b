"""Resizing and cropping whole stereo samples, ground truth included (disparities scale with the width)."""

from __future__ import annotations

import cv2
import numpy as np

from .sample import StereoSample


def rescale_sample(sample: StereoSample, scale: float) -> StereoSample:
    """Images resized by ``scale`` (area averaging); disparity maps by nearest neighbour, times ``scale``;
    masks by nearest neighbour. Right-view ground truth is dropped."""
    if scale == 1.0:
        return sample
    height, width = max(1, round(sample.height * scale)), max(1, round(sample.width * scale))

    def resize(array: np.ndarray | None, interpolation: int) -> np.ndarray | None:
        if array is None:
            return None
        resized = cv2.resize(array.astype(np.uint8) if array.dtype == bool else array, (width, height),
                             interpolation=interpolation)
        return resized.astype(bool) if array.dtype == bool else np.ascontiguousarray(resized)

    disparity = resize(sample.disparity, cv2.INTER_NEAREST)
    return StereoSample(
        left=resize(sample.left, cv2.INTER_AREA), right=resize(sample.right, cv2.INTER_AREA),
        disparity=None if disparity is None else (disparity * np.float32(scale)).astype(np.float32),
        valid=resize(sample.valid, cv2.INTER_NEAREST), occlusion=resize(sample.occlusion, cv2.INTER_NEAREST),
        meta={**sample.meta, "scale": scale},
    )


class CropSizeError(ValueError):
    """A crop larger than the image it is taken from."""


def centre_crop(sample: StereoSample, size: tuple[int, int]) -> StereoSample:
    """The central ``size`` = (H, W) window.

    Raises:
        CropSizeError: ``size`` is larger than the sample on a side (a crop would silently be the whole
            side otherwise).
    """
    if size[0] > sample.height or size[1] > sample.width:
        raise CropSizeError(f"crop {size[0]}x{size[1]} (HxW) is larger than the image, {sample.height}x{sample.width}; "
                            "give a crop no larger than the image (after any scale)")
    height, width = size
    top, left = (sample.height - height) // 2, (sample.width - width) // 2
    window = (slice(top, top + height), slice(left, left + width))
    fields = ("left", "right", "disparity", "valid", "occlusion", "disparity_right", "valid_right", "occlusion_right")
    changes = {name: None if getattr(sample, name) is None else np.ascontiguousarray(getattr(sample, name)[window])
               for name in fields}
    return sample.replace(**changes)
