"""PSMNet's concatenation cost volume."""

from __future__ import annotations

from torch import Tensor


def concatenation_volume(left: Tensor, right: Tensor, num_disparities: int) -> Tensor:
    """Stack left features with right features shifted by each candidate disparity.

    Entry ``[:, :, d, y, x]`` holds ``[left(y, x), right(y, x − d)]`` for ``x ≥ d`` and zeros where
    ``x − d`` falls outside the right image.

    Shapes: left, right (B, C, h, w) → (B, 2C, num_disparities, h, w), same dtype and device.
    """
    batch, channels, height, width = left.shape
    volume = left.new_zeros(batch, 2 * channels, num_disparities, height, width)
    for d in range(min(num_disparities, width)):
        volume[:, :channels, d, :, d:] = left[..., d:]
        volume[:, channels:, d, :, d:] = right[..., : width - d]
    return volume
