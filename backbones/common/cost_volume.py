"""Cost volumes of the PSMNet family, built from left and right feature maps.

Convention: at disparity d, left column x is compared with right column x−d; entries whose right
column would be outside the image are 0. Both functions can write into a slice of a larger buffer
(``out``), which is how PCWNet lays a correlation and a concatenation volume side by side.
"""

from __future__ import annotations

from torch import Tensor


def _volume_buffer(like: Tensor, channels: int, num_disparities: int, out: Tensor | None) -> Tensor:
    """``out`` (checked to be (B, channels, D, h, w)), or a new zero volume of that shape."""
    batch, _, height, width = like.shape
    shape = (batch, channels, num_disparities, height, width)
    if out is None:
        return like.new_zeros(shape)
    if tuple(out.shape) != shape:
        raise ValueError(f"out must have shape {shape}, got {tuple(out.shape)}")
    return out


def groupwise_correlation_volume(
    left: Tensor, right: Tensor, num_disparities: int, num_groups: int, out: Tensor | None = None
) -> Tensor:
    """Group-wise correlation (Guo et al., GwcNet, CVPR 2019).

    The C channels are split into ``num_groups`` consecutive groups of C/G channels; entry
    ``[:, g, d, y, x]`` is the mean over group g of ``left(y, x)·right(y, x − d)``, and 0 where x < d.

    Args:
        left, right: (B, C, h, w), C divisible by G.
        num_disparities: D.
        num_groups: G.
        out: optional zero-filled (B, G, D, h, w) buffer (e.g. a channel slice of a larger volume)
            to write into.

    Returns:
        (B, G, D, h, w), same dtype and device as ``left`` (``out`` itself when given).
    """
    batch, channels, height, width = left.shape
    if channels % num_groups:
        raise ValueError(f"{channels} feature channels cannot be split into {num_groups} equal groups")
    per_group = channels // num_groups
    volume = _volume_buffer(left, num_groups, num_disparities, out)
    for d in range(min(num_disparities, width)):
        product = left[..., d:] * right[..., : width - d]  # (B, C, h, w − d)
        volume[:, :, d, :, d:] = product.view(batch, num_groups, per_group, height, width - d).mean(2)
    return volume


def concatenation_volume(left: Tensor, right: Tensor, num_disparities: int, out: Tensor | None = None) -> Tensor:
    """Left features stacked with right features shifted by each disparity (PSMNet).

    Entry ``[:, :, d, y, x]`` holds ``[left(y, x), right(y, x − d)]`` for x ≥ d and zeros elsewhere.

    Args:
        left, right: (B, C, h, w).
        num_disparities: D.
        out: optional zero-filled (B, 2C, D, h, w) buffer to write into.

    Returns:
        (B, 2C, D, h, w): channels [0, C) the left features, [C, 2C) the shifted right ones; same dtype
        and device as ``left`` (``out`` itself when given).
    """
    channels, width = left.shape[1], left.shape[-1]
    volume = _volume_buffer(left, 2 * channels, num_disparities, out)
    for d in range(min(num_disparities, width)):
        volume[:, :channels, d, :, d:] = left[..., d:]
        volume[:, channels:, d, :, d:] = right[..., : width - d]
    return volume
