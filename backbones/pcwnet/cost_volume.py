"""Stereo matching volumes of the PCWNet branch.

* :func:`matching_volume`: the 3-D network's input at one pyramid level, the group-wise correlation
  volume (Guo et al., GwcNet) and the concatenation volume (PSMNet) written side by side into one
  buffer (both from :mod:`evidential_fusion_backbones.common.cost_volume`).
* :func:`refinement_correlation`: the 1-group correlation over ±radius column offsets that feeds the
  refinement net, including the official layout of its negative offsets (see there).

Convention: at disparity d, left column x is compared with right column x−d; entries whose right
column would be outside the image are 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from evidential_fusion_backbones.common.cost_volume import concatenation_volume, groupwise_correlation_volume


def matching_volume(
    left_correlation: Tensor,
    right_correlation: Tensor,
    left_concat: Tensor,
    right_concat: Tensor,
    num_disparities: int,
    num_groups: int,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> Tensor:
    """Group-wise correlation and concatenation volume at one level.

    Args:
        left_correlation, right_correlation: (B, C, h, w) features, C divisible by ``num_groups``.
        left_concat, right_concat: (B, C', h, w) features.
        num_disparities: D, the number of disparities at this level.
        num_groups: G; channel group g of the correlation part is the mean over the group's channels
            of left·right.
        memory_format: the volume's layout; ``torch.channels_last_3d`` writes the same values
            straight into a channels-last buffer (what the 3-D network then reads), with no
            default-layout volume and copy beside it.

    Returns:
        (B, G + 2C', D, h, w): channels [0, G) the correlation, [G, G+C') the left concat features,
        [G+C', G+2C') the shifted right concat features; zero where x < d.
    """
    batch, _, height, width = left_correlation.shape
    concat_channels = left_concat.shape[1]
    shape = (batch, num_groups + 2 * concat_channels, num_disparities, height, width)
    dtype, device = left_correlation.dtype, left_correlation.device
    volume = torch.empty(shape, dtype=dtype, device=device, memory_format=memory_format).zero_()
    groupwise_correlation_volume(
        left_correlation, right_correlation, num_disparities, num_groups, out=volume[:, :num_groups]
    )
    concatenation_volume(left_concat, right_concat, num_disparities, out=volume[:, num_groups:])
    return volume


def refinement_correlation(left: Tensor, right: Tensor, radius: int) -> Tensor:
    """Channel-mean correlation of two full-resolution feature maps over 2·radius+1 column offsets.

    Args:
        left, right: (B, C, H, W); ``right`` is already warped towards the left view.
        radius: r; offsets k = −r … r, output channel r + k.

    Returns:
        (B, 2r+1, H, W). For k ≥ 0, channel r+k at column x ≥ k holds mean_c(left[x]·right[x−k]).
        For k < 0 the layout is the official ELFNet one, kept for checkpoint compatibility: only the
        first n = min(|k|, W) columns are filled, with mean_c(left[x]·right[W−n+x]) (the official code
        slices ``[:-k]`` with a negative k, which selects the *first* |k| columns). Everything else is 0.
    """
    batch, _, height, width = left.shape
    volume = left.new_zeros((batch, 2 * radius + 1, height, width))
    volume[:, radius] = (left * right).mean(1)
    for k in range(1, radius + 1):
        if k < width:
            volume[:, radius + k, :, k:] = (left[..., k:] * right[..., : width - k]).mean(1)
        n = min(k, width)
        volume[:, radius - k, :, :n] = (left[..., :n] * right[..., width - n :]).mean(1)
    return volume
