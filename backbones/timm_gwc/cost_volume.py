"""Group-wise correlation cost volume (Guo et al., GwcNet, CVPR 2019)."""

from __future__ import annotations

from torch import Tensor


def groupwise_correlation_volume(left: Tensor, right: Tensor, num_disparities: int, num_groups: int) -> Tensor:
    """Per-group mean inner product of left features with right features shifted by each disparity.

    The C channels are split into ``num_groups`` consecutive groups of C/G channels; entry
    ``[:, g, d, y, x]`` is the mean over group g of ``left(y, x)·right(y, x − d)``, and 0 where
    ``x − d < 0``.

    Shapes: left, right (B, C, h, w) with C divisible by G → (B, G, num_disparities, h, w).
    """
    batch, channels, height, width = left.shape
    if channels % num_groups:
        raise ValueError(f"{channels} feature channels cannot be split into {num_groups} equal groups")
    per_group = channels // num_groups
    volume = left.new_zeros(batch, num_groups, num_disparities, height, width)
    for d in range(min(num_disparities, width)):
        product = left[..., d:] * right[..., : width - d]  # (B, C, h, w − d)
        volume[:, :, d, :, d:] = product.view(batch, num_groups, per_group, height, width - d).mean(dim=2)
    return volume
