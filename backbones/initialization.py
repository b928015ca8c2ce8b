"""Weight initialisation shared by the cost-volume networks of the PSMNet family (PSMNet, PCWNet)."""

from __future__ import annotations

import math

from torch import nn


def fan_out_normal_init_(model: nn.Module) -> None:
    """In place: Conv2d/Conv3d weights ~ N(0, 2/fan_out) with fan_out = output channels × kernel
    volume, BatchNorm scale 1 and shift 0; transposed convolutions keep PyTorch's default."""
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.Conv3d):
            fan_out = module.out_channels * math.prod(module.kernel_size)
            nn.init.normal_(module.weight, 0.0, math.sqrt(2.0 / fan_out))
        elif isinstance(module, nn.modules.batchnorm._BatchNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
