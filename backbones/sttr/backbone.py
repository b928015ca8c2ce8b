"""STTR's contracting feature path: a small ResNet with spatial pyramid pooling (SPP).

Input: left and right images stacked, (2B, 3, H, W). Output: the four scales the tokenizer expands
from, every one of them stacked the same way (B left maps, then B right maps):

    0: (2B,   3, H,          W)           the images themselves
    1: (2B,  64, ⌈H/4⌉,      ⌈W/4⌉)
    2: (2B, 128, ⌈H/8⌉,      ⌈W/8⌉)
    3: (2B, 128, ⌈H/16⌉,     ⌈W/16⌉)      4 SPP branches × 32 channels

The largest SPP branch average-pools 16×16 cells of the 1/8 map, so H and W must satisfy
⌈⌈⌈H/2⌉/2⌉/2⌉ ≥ 16, i.e. H, W ≥ :data:`MIN_INPUT_SIZE` = 121.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.common.layers import residual_unit

from .layers import PairBatchNorm2d, conv3x3

SPP_POOL_SIZES = (16, 8, 4, 2)
MIN_INPUT_SIZE = 121  # smallest H (and W) whose 1/8 map, ⌈H/8⌉, still holds one 16×16 SPP cell


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> list[nn.Module]:
    """3×3 conv (no bias) → pair BatchNorm → ReLU, as a list to splice into a Sequential."""
    return [conv3x3(in_channels, out_channels, stride), PairBatchNorm2d(out_channels, inplace=True),
            nn.ReLU(inplace=True)]


class BasicBlock(nn.Module):
    """ResNet basic block (two 3×3 convs) with per-pair BatchNorm and a ReLU after the sum, in the official
    STTR key layout (``conv1``, ``bn1``, ``conv2``, ``bn2``, ``downsample.{0,1}``); the unit itself is
    :func:`~evidential_fusion_backbones.common.layers.residual_unit`. (2B, Cin, H, W) → (2B, C, H/s, W/s)."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_channels, channels, stride)
        self.bn1 = PairBatchNorm2d(channels, inplace=True)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(channels, channels)
        self.bn2 = PairBatchNorm2d(channels, inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, kernel_size=1, stride=stride, bias=False),
                PairBatchNorm2d(channels, inplace=True),
            )

    def forward(self, x: Tensor) -> Tensor:
        return residual_unit(x, self._body, self.downsample, after=self.relu)

    def _body(self, x: Tensor) -> Tensor:
        return self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))


def residual_stage(in_channels: int, channels: int, blocks: int, stride: int) -> nn.Sequential:
    """``blocks`` basic blocks, the first one strided."""
    layers = [BasicBlock(in_channels, channels, stride)]
    layers += [BasicBlock(channels, channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def spp_branch(pool: int, in_channels: int = 128, out_channels: int = 32) -> nn.Sequential:
    """pool×pool average pooling → 1×1 conv → pair BatchNorm → ReLU."""
    return nn.Sequential(
        nn.AvgPool2d(pool, stride=pool),
        nn.Conv2d(in_channels, out_channels, kernel_size=1, bias=False),
        PairBatchNorm2d(out_channels, inplace=True),
        nn.ReLU(inplace=True),
    )


class SppBackbone(nn.Module):
    """in_conv (1/2) → resblock_1 (1/4) → resblock_2 (1/8) → 4 SPP branches resized to 1/16."""

    def __init__(self) -> None:
        super().__init__()
        self.in_conv = nn.Sequential(*conv_bn_relu(3, 16, stride=2), *conv_bn_relu(16, 16), *conv_bn_relu(16, 32))
        self.resblock_1 = residual_stage(32, 64, blocks=3, stride=2)
        self.resblock_2 = residual_stage(64, 128, blocks=3, stride=2)
        for index, pool in enumerate(SPP_POOL_SIZES, start=1):
            self.add_module(f"branch{index}", spp_branch(pool))

    def forward(self, images: Tensor) -> list[Tensor]:
        """(2B, 3, H, W) stacked pairs → [images, 1/4, 1/8, 1/16 features] (see the module docstring)."""
        height, width = images.shape[-2:]
        quarter = self.resblock_1(self.in_conv(images))
        eighth = self.resblock_2(quarter)
        spp_size = (math.ceil(height / 16), math.ceil(width / 16))
        pyramid = [
            F.interpolate(getattr(self, f"branch{i}")(eighth), size=spp_size, mode="bilinear", align_corners=False)
            for i in range(1, len(SPP_POOL_SIZES) + 1)
        ]
        return [images, quarter, eighth, torch.cat(pyramid, dim=1)]
