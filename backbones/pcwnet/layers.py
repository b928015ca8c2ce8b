"""Convolution units of the PCWNet branch beyond the shared ones (:mod:`evidential_fusion_backbones.common.layers`).

The layout follows the official ELFNet checkpoint (see the naming scheme of the shared module): Mish
is PCWNet's activation, and every conv-BN unit folds its BatchNorm in eval mode.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from evidential_fusion_backbones.common.layers import Mish, conv_bn_2d, conv_bn_3d, with_activation


def use_channels_last(training: bool, x: Tensor) -> bool:
    """Whether to run the following convolutions channels-last (2-D) or channels-last-3d (the cost
    aggregation): in eval mode in float32 only.

    Measured faster for the folded conv-BN layers in eval; under autocast (bf16 on a CPU without
    native bf16 instructions in particular) oneDNN's channels-last path was far slower, so it is off.
    """
    return not training and x.dtype == torch.float32 and not torch.is_autocast_enabled(x.device.type)


def conv_bn_mish_3d(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """``Sequential(conv_bn_3d(3×3×3), Mish)``: keys ``.0.0.weight``, ``.0.1.*``.

    (B, C_in, D, H, W) → (B, C_out, D/stride, H/stride, W/stride).
    """
    return with_activation(conv_bn_3d(in_channels, out_channels, 3, stride))


def projection_head_2d(in_channels: int, hidden_channels: int, out_channels: int) -> nn.Sequential:
    """3×3 conv-BN, Mish, then a plain 1×1 conv (no BN, no bias): keys ``.0.0``, ``.0.1``, ``.2``.

    (B, C_in, H, W) → (B, C_out, H, W).
    """
    return nn.Sequential(
        conv_bn_2d(in_channels, hidden_channels, 3),
        Mish(inplace=True),
        nn.Conv2d(hidden_channels, out_channels, 1, bias=False),
    )

